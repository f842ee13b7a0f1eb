"""The CPU default's 3D training step before and after a code change, side by side.

Usage:
    git worktree add /tmp/wt54 54a088c
    python benchmarks/model3d_before_after.py --before /tmp/wt54 [--variants bu buol]
        [--batch 8] [--steps 5] [--bf16]
    (also: python benchmarks/model3d.py --compare before-after --before /tmp/wt54)

"before" is the checkout at ``--before`` (its ``src`` on ``PYTHONPATH``, its ``conf``), "after"
this one. Each runs in its own worker process with one thread, on the same inputs: the first
``--batch`` test frames of the default benchmark lifted from their ground-truth 2D by this
checkout (``frames3d.lifted_batch``), saved once and loaded by both. Each worker builds the
variant's ``stage3d.model`` and ``stage3d.loss`` from its own ``conf`` after
``torch.manual_seed(0)`` and runs training steps (forward, loss, backward, Adam) when told to;
the driver alternates the two, swapping who goes first every step, so a change of load on the
machine hits both. Step 0 warms up. Prints per variant the median step time of each side, the
activation memory per sample (bytes autograd saves for backward, ``frames3d.SavedBytes``: a
property of the network, not of the allocator), each worker's peak RSS and the losses; then
the ratio of the medians and the median of the per-step ratios (each step's two runs are
neighbours in time). The last line is ``ratio <after / before median step time>`` of the last
variant.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
AFTER = HERE.parent


def worker(args) -> None:
    """Serve ``step`` / ``quit`` lines on stdin, one JSON line per reply on stdout."""
    import resource

    import hydra
    import torch
    from hydra import compose, initialize_config_dir

    import buol
    from buol.geometry import lengths  # noqa: F401 - registers the ${buol.*} resolvers

    sys.path.insert(0, str(HERE))
    from frames3d import SavedBytes

    torch.set_num_threads(1)
    torch.set_flush_denormal(True)  # as buol.pipeline.run does
    data = torch.load(args.inputs, weights_only=True)
    lifted, targets = data["lifted"], data["batch"]
    with initialize_config_dir(version_base="1.3", config_dir=str(Path(args.conf).resolve())):
        cfg = compose("train", overrides=[f"model={args.variant}"])
    torch.manual_seed(0)
    model = hydra.utils.instantiate(cfg.model.stage3d.model).train()
    loss_fn = hydra.utils.instantiate(cfg.model.stage3d.loss)
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-4)
    parameters = sum(p.numel() for p in model.parameters())
    reply = {"src": str(Path(buol.__file__).parents[1]), "parameters": parameters}
    print(json.dumps(reply), flush=True)
    for line in sys.stdin:
        if line.strip() != "step":
            break
        start = time.perf_counter()
        autocast = torch.autocast("cpu", dtype=torch.bfloat16, enabled=args.bf16)
        with SavedBytes() as saved, autocast:
            outputs = model(lifted)  # training mode: stride-2 outputs, sampled by the loss
            loss = sum(loss_fn(outputs, targets, lifted["mask"]).values())
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        reply = {"time": time.perf_counter() - start, "saved": saved.total, "loss": loss.item()}
        print(json.dumps(reply), flush=True)
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: KiB
    print(json.dumps({"rss_mib": rss}), flush=True)


class Worker:
    """One worker process of one side; ``ask`` sends a line and reads its JSON reply."""

    def __init__(self, checkout: Path, variant: str, inputs: str, bf16: bool) -> None:
        env = dict(os.environ, PYTHONPATH=str(checkout / "src"), OMP_NUM_THREADS="1",
                   MKL_NUM_THREADS="1")  # fmt: skip
        command = [sys.executable, __file__, "--worker", "--variant", variant,
                   "--inputs", inputs, "--conf", str(checkout / "conf")]  # fmt: skip
        command += ["--bf16"] if bf16 else []
        self.process = subprocess.Popen(command, env=env, stdin=subprocess.PIPE,
                                        stdout=subprocess.PIPE, text=True)  # fmt: skip
        self.info = self.read()
        if Path(self.info["src"]).resolve() != (checkout / "src").resolve():
            raise SystemExit(f"worker imported buol from {self.info['src']}, not {checkout}/src")

    def read(self) -> dict:
        line = self.process.stdout.readline()
        if not line:
            raise SystemExit(f"worker exited with {self.process.wait()}")
        return json.loads(line)

    def ask(self, command: str) -> dict:
        self.process.stdin.write(command + "\n")
        self.process.stdin.flush()
        return self.read()

    def close(self) -> dict:
        reply = self.ask("quit")
        self.process.wait()
        return reply


def save_inputs(variant: str, root: str, frames: int, path: str) -> int:
    """Lift the first ``frames`` test frames with this checkout; returns the lifted voxels."""
    import torch

    sys.path.insert(0, str(HERE))
    from frames3d import lifted_batch

    lifted, batch, _ = lifted_batch(variant, root, frames)
    batch = {k: v for k, v in batch.items() if isinstance(v, torch.Tensor)}
    torch.save({"lifted": lifted, "batch": batch}, path)
    return int(lifted["mask"].sum())


def compare(variant: str, args, inputs: str) -> float:
    sides = {"before": Path(args.before).resolve(), "after": AFTER}
    workers = {side: Worker(path, variant, inputs, args.bf16) for side, path in sides.items()}
    times = {side: [] for side in sides}
    saved, losses = {}, {side: [] for side in sides}
    for step in range(args.steps + 1):  # step 0 warms up both
        order = list(sides) if step % 2 == 0 else list(sides)[::-1]
        for side in order:
            reply = workers[side].ask("step")
            saved[side] = reply["saved"]
            losses[side].append(round(reply["loss"], 3))
            if step:
                times[side].append(reply["time"])
    rss = {side: w.close()["rss_mib"] for side, w in workers.items()}
    med = {side: statistics.median(t) for side, t in times.items()}
    ratio = med["after"] / med["before"]
    # each step's two runs are neighbours in time: their ratio cancels slow load changes
    paired = statistics.median(a / b for a, b in zip(times["after"], times["before"]))
    print(f"{variant}: {args.batch} test frames, grid 64^3, bf16 {args.bf16}, one thread per "
          f"side, load average {os.getloadavg()[0]:.1f}")  # fmt: skip
    for side in sides:
        print(f"  {side} ({sides[side]}): {workers[side].info['parameters']:,} parameters, "
              f"{med[side]:.2f} s per step (steps {[round(t, 2) for t in times[side]]}), "
              f"activations {saved[side] / 2**20 / args.batch:.0f} MiB per sample, "
              f"peak RSS {rss[side]:.0f} MiB, losses {losses[side]}")  # fmt: skip
    print(f"  ratio {variant} after / before {ratio:.2f} (of the medians; paired per step "
          f"{paired:.2f})")  # fmt: skip
    return ratio


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--before", help="checkout of the earlier commit (git worktree add)")
    parser.add_argument("--root", default="data/synthetic")
    parser.add_argument("--variants", nargs="+", default=["bu", "buol"])
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--steps", type=int, default=5)
    parser.add_argument("--bf16", action="store_true", help="CPU autocast (Lightning bf16-mixed)")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--variant", help=argparse.SUPPRESS)
    parser.add_argument("--inputs", help=argparse.SUPPRESS)
    parser.add_argument("--conf", help=argparse.SUPPRESS)
    args, _ = parser.parse_known_args()
    if args.worker:
        return worker(args)
    if not args.before or not (Path(args.before) / "src" / "buol").is_dir():
        raise SystemExit("--before must be a checkout holding src/buol (git worktree add DIR REV)")
    ratio = None
    with tempfile.TemporaryDirectory() as tmp:
        for variant in args.variants:
            inputs = str(Path(tmp) / f"{variant}.pt")
            voxels = save_inputs(variant, args.root, args.batch, inputs)
            print(f"{variant}: lifted voxels per frame {voxels / args.batch:,.0f}")
            ratio = compare(variant, args, inputs)
    print(f"ratio {ratio:.2f}")


if __name__ == "__main__":
    main()
