"""The local pool of ``make ablations``: dependencies, concurrency, failures, resume."""

from __future__ import annotations

import json
import sys
import textwrap

from ablations.pool import plan, run_pool

# Stands in for train.py: logs its start and end, fails for seed 9's 2D stage, else writes the
# file a finished task leaves (model2d.ckpt for stage=2d, test_metrics.json for a row).
FAKE = textwrap.dedent(
    """
    import json, os, sys, time
    args = dict(a.split("=", 1) for a in sys.argv[1:])
    folder, log = args["hydra.run.dir"], os.environ["FAKE_LOG"]
    stage2d = args.get("stage") == "2d"
    with open(log, "a") as f:
        f.write(json.dumps(["start", os.path.basename(folder), time.time()]) + "\\n")
    time.sleep(0.4)
    if stage2d and args["seed"] == "9":
        sys.exit(3)
    name = "model2d.ckpt" if stage2d else "test_metrics.json"
    open(os.path.join(folder, name), "w").write(os.environ["OMP_NUM_THREADS"])
    with open(log, "a") as f:
        f.write(json.dumps(["end", os.path.basename(folder), time.time()]) + "\\n")
    """
)


def _run(tasks, tmp_path, *, jobs, threads):
    fake = tmp_path / "fake.py"
    fake.write_text(FAKE)
    program = [sys.executable, str(fake)]
    return run_pool(tasks, tmp_path / "sweep", jobs=jobs, threads=threads, program=program)


def _events(path):
    return [json.loads(line) for line in path.read_text().splitlines()]


def test_rows_wait_for_their_seed_and_at_most_jobs_run_at_once(tmp_path, monkeypatch):
    log = tmp_path / "events.jsonl"
    monkeypatch.setenv("FAKE_LOG", str(log))
    tasks = plan(["0", "1"], ["bu", "buol"], ["+sweep=ablation"])
    assert [t.name for t in tasks] == [
        "2d_seed0", "2d_seed1", "0_bu_seed0", "1_buol_seed0", "2_bu_seed1", "3_buol_seed1"
    ]  # fmt: skip
    assert "stage=2d" in tasks[0].overrides and "+row=bu" in tasks[0].overrides
    failed = _run(tasks, tmp_path, jobs=2, threads=1)
    assert failed == []
    events = _events(log)
    ends = {name: t for kind, name, t in events if kind == "end"}
    starts = {name: t for kind, name, t in events if kind == "start"}
    for row in ("0_bu_seed0", "1_buol_seed0"):
        assert starts[row] >= ends["2d_seed0"]
    running = max(sum(starts[n] <= t < ends[n] for n in starts) for t in starts.values())
    assert running == 2  # both slots used, never more
    assert (tmp_path / "sweep" / "0_bu_seed0" / "test_metrics.json").read_text() == "1"
    timeline = json.loads((tmp_path / "sweep" / "pool.json").read_text())
    assert all(v["state"] == "done" and v["rc"] == 0 for v in timeline.values())

    # A second pass over the same folder finds every task done and starts nothing.
    log.unlink()
    assert _run(tasks, tmp_path, jobs=2, threads=1) == []
    assert not log.exists()


def test_a_failed_2d_stage_skips_its_rows_only(tmp_path, monkeypatch):
    log = tmp_path / "events.jsonl"
    monkeypatch.setenv("FAKE_LOG", str(log))
    tasks = plan(["9", "0"], ["bu"], [])
    failed = _run(tasks, tmp_path, jobs=1, threads=2)
    assert failed == ["2d_seed9", "0_bu_seed9"]
    started = [name for kind, name, _ in _events(log) if kind == "start"]
    assert started == ["2d_seed9", "2d_seed0", "1_bu_seed0"]  # seed 0 still ran, in order
    timeline = json.loads((tmp_path / "sweep" / "pool.json").read_text())
    assert timeline["2d_seed9"]["rc"] == 3 and timeline["0_bu_seed9"]["state"] == "skipped"
    assert (tmp_path / "sweep" / "2d_seed9" / "process.log").is_file()


def test_the_command_line_narrows_the_sweep_grid_and_passes_the_rest_on(tmp_path, monkeypatch):
    import ablations.run as run

    seen = {}

    def fake_pool(tasks, sweep, *, jobs, threads):
        seen.update(tasks=tasks, jobs=jobs, threads=threads)
        return ["0_bu_gtgeom_seed1"]

    monkeypatch.setattr(run, "run_pool", fake_pool)
    monkeypatch.setenv("OMP_NUM_THREADS", "3")
    failed, how = run._pool("geometry", ["seed=1", "trainer.fast_dev_run=true"], tmp_path, 2)
    assert failed == ["0_bu_gtgeom_seed1"] and seen["jobs"] == 2 and seen["threads"] == 3
    names = [t.name for t in seen["tasks"]]
    assert names == ["2d_seed1", "0_bu_gtgeom_seed1", "1_buol_gtgeom_seed1"]
    row = seen["tasks"][2].overrides
    assert row[:2] == ["+sweep=geometry", "trainer.fast_dev_run=true"]
    assert "seed=1" in row and "+row=buol_gtgeom" in row and "seed=0" not in row
    assert "2 processes with 3 thread(s)" in how
