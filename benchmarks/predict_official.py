"""Wall time and peak RSS of ``predict.py`` on one paper-scale photo from a released-layout file.

Usage: ``python benchmarks/predict_official.py [--threads 2] [--region room frustum]
[--photo PATH] [--keep DIR]``.

The weights are random, exported by ``buol.official``'s exporter in the layout of
``front3d.pth`` (975 entries), so ``predict.py experiment=front3d_paper ckpt_path=FILE`` reads
them as it reads the released file. Random weights lift almost nothing, so a few biases are set
for the 3D network to have work: the depth head predicts about 3 m, every depth plane is
occupied and the 2D semantics are ``wall`` everywhere (a room layout). ``--region room`` lifts
the official region, which is then a band from 3 planes before the depth to 5 behind it;
``--region frustum`` (``far_bound=frustum``) lifts everything behind the depth up to 6 m, more
than a real room: the two bracket a real photo's 3D cost. Each run is a fresh ``python
predict.py`` process (imports, model build and load, one image, the five outputs), timed
from outside; its CPU seconds are the child's ``wait4`` usage, its peak RSS its ``VmHWM``.
The machine may be shared: the figures are upper bounds.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
PHOTO = ROOT.parent / "shared" / "reference-data" / "front3d-sample" / "rgb_0007.png"
WALL = 10  # buol's class id of wall (buol.classes)


def paper_module():
    """A random paper-scale ``Stage3D`` with the biases above, in eval mode."""
    from buol.official.build import build_stage3d, compose_experiment

    torch.manual_seed(0)
    module = build_stage3d(compose_experiment("front3d"))
    depth = module.model2d.depth.heads
    with torch.no_grad():
        depth["depth"][-1].bias.fill_(3.0)  # metres
        depth["occupancy2d"][-1].bias.fill_(2.0)  # sigmoid 0.88: occupied
        module.model2d.semantic.heads["semantic2d"][-1].bias[WALL] += 5.0
    return module.eval()


def released_file(out: Path, module) -> Path:
    """``module``'s weights in the released layout at ``out`` (wrapped as main.py saves)."""
    from buol.official.reader import official_table, to_official

    state = to_official(module.state_dict(), official_table())
    torch.save({"start_iter": 0, "state_dict": state}, out)
    return out


def run_predict(ckpt: Path, photo: Path, out: Path, threads: int, region: str) -> tuple:
    """(wall seconds, CPU seconds, peak RSS in GiB) of one ``python predict.py`` process;
    exits when it fails."""
    args = [sys.executable, str(ROOT / "predict.py"), "experiment=front3d_paper",
            f"ckpt_path={ckpt}", f"input={photo}", "intrinsics=front3d", f"out={out}",
            f"paths.output_dir={out}/hydra", f"hydra.run.dir={out}/hydra"]  # fmt: skip
    if region == "frustum":
        args.append("+model.stage3d.lifting.far_bound=frustum")
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))
    out.mkdir(parents=True, exist_ok=True)
    log = out / "predict.log"
    start = time.perf_counter()
    with open(log, "w") as handle:
        child = subprocess.Popen(args, env=env, stdout=handle, stderr=subprocess.STDOUT, cwd=ROOT)
        peak = [0]
        watch = threading.Thread(target=_watch_peak, args=(child.pid, peak), daemon=True)
        watch.start()
        _, status, usage = os.wait4(child.pid, 0)
    seconds = time.perf_counter() - start
    child.returncode = os.waitstatus_to_exitcode(status)
    if child.returncode != 0:
        raise SystemExit(f"predict.py failed ({child.returncode}):\n{log.read_text()[-3000:]}")
    return seconds, usage.ru_utime + usage.ru_stime, peak[0] / 2**20  # KiB -> GiB


def _watch_peak(pid: int, peak: list[int]) -> None:
    """Keep ``VmHWM`` (KiB) of ``pid`` in ``peak[0]`` until it exits. Not ``ru_maxrss``: a
    forked child's counts this process's memory from before its ``exec``."""
    status = Path(f"/proc/{pid}/status")
    while True:
        try:
            text = status.read_text()
        except OSError:
            return
        for line in text.splitlines():
            if line.startswith("VmHWM:"):
                peak[0] = max(peak[0], int(line.split()[1]))
        time.sleep(0.2)


def stages(module, image: torch.Tensor, k: torch.Tensor) -> dict:
    """Every output of the inference chain (``buol.predict.model.infer``), flattened."""
    with torch.no_grad():
        out2d = module.outputs2d(image, None)
        lifted = module.lifting(depth=out2d["depth"], intrinsic=k,
                                semantic2d=out2d["semantic2d"],
                                occupancy2d=out2d.get("occupancy2d"))  # fmt: skip
        outputs = {"out2d": out2d, "pan2d": module._panoptic2d(out2d), "lifted": lifted,
                   "out3d": module.model(lifted)}  # fmt: skip
        frame = module.predict_panoptic({"image": image, "intrinsic": k}, outputs)[0]
    flat = {f"{stage}/{key}": value for stage in ("out2d", "lifted", "out3d")
            for key, value in outputs[stage].items() if torch.is_tensor(value)}  # fmt: skip
    return flat | {f"panoptic/{key}": value for key, value in frame.items()}


def parity(module, ckpt: Path, photo: Path) -> None:
    """Print the max |original - read back| of every output of every stage on ``photo``."""
    import numpy as np
    from PIL import Image

    from buol.geometry import FRONT3D_INTRINSICS
    from buol.official.build import compose_experiment
    from buol.predict.images import fit_to_model
    from buol.predict.model import load_stage3d

    rgb = np.asarray(Image.open(photo).convert("RGB"))
    camera = FRONT3D_INTRINSICS.rescale(rgb.shape[1], rgb.shape[0])
    prepared = fit_to_model(rgb, camera, (320, 240), fit="official")
    image = torch.from_numpy(prepared.image).permute(2, 0, 1)[None].float() / 255
    k = torch.from_numpy(prepared.camera.rescale(160, 120).matrix()).float()[None]
    want = stages(module, image, k)
    got = stages(load_stage3d(ckpt, compose_experiment("front3d")), image, k)
    for key, value in want.items():
        error = (got[key].double() - value.double()).abs().max()
        print(f"parity {key} {tuple(value.shape)}: max error {float(error):.3g}")


def labelled_voxels(out: Path) -> int:
    """Labelled voxels of the written ``NAME.npz`` (the 3D network had work)."""
    import numpy as np

    (volumes,) = [p for p in out.glob("*.npz") if not p.name.endswith("_2d.npz")]
    return int((np.load(volumes)["semantic"] > 0).sum())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--region", nargs="+", default=["room", "frustum"],
                        choices=["room", "frustum"])  # fmt: skip
    parser.add_argument("--photo", type=Path, default=PHOTO)
    parser.add_argument("--keep", type=Path, default=None, help="keep the outputs here")
    parser.add_argument("--parity", action="store_true",
                        help="max error of every stage, original vs read back")  # fmt: skip
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        module = paper_module()
        ckpt = released_file(tmp / "front3d.pth", module)
        if args.parity:
            parity(module, ckpt, args.photo)
        print(f"released-layout file: {ckpt.stat().st_size / 2**20:.0f} MiB; photo {args.photo}")
        for region in args.region:
            out = (args.keep or tmp) / region
            seconds, cpu, peak = run_predict(ckpt, args.photo, out, args.threads, region)
            voxels = labelled_voxels(out)
            print(f"region={region}: {seconds:.1f} s wall, {cpu:.1f} s CPU, peak RSS "
                  f"{peak:.2f} GiB, {voxels} labelled output voxels ({args.threads} threads; "
                  f"load average {os.getloadavg()[0]:.1f})")  # fmt: skip


if __name__ == "__main__":
    main()
