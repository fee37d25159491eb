"""hil operability: the sea-state grid on Dask (LocalCluster, an explicit scheduler, 1 vs 2 workers, a killed
worker), agreement with hil sim, the CSV / JSON / PNG and the envelope's boundary; hil tune on the same executor."""

from __future__ import annotations

import argparse
import contextlib
import csv
import io
import json
import math
import os
import signal
import time
from pathlib import Path

import pytest

from hil.core.params import load_config
from hil.tools import operability as op
from hil.tools import operability_output as op_out
from hil.tools import tune
from hil.tools.cli import main
from hil.tools.commands import operability as op_command
from hil.tools.executor import DaskExecutor, split_batches
from simulated_bus.proc import python_cmd, run_process

# a small grid: 2 Hs x 2 T x 2 seeds x 1 s = 8 runs (the platform ramps in over its first 5 s: the
# error ratios are those of the ramp, which is all these tests need, cells that differ)
DURATION_S = "1"
GRID = ["--hs", "0.5,3", "--period", "5,11", "--seeds", "2", "--duration", DURATION_S, "--no-progress"]
# its first row (Hs 0.5 m): 4 runs whose cells are the grid's own (each cell is a function of its runs only)
ROW = ["--hs", "0.5", *GRID[2:]]


def _row(cells: list[dict]) -> list[dict]:
    return [c for c in cells if c["hs_m"] == 0.5]


def _parse(argv: list[str]) -> argparse.Namespace:
    ap = argparse.ArgumentParser()
    op_command.add_arguments(ap)
    return ap.parse_args(argv)


def _cli(argv: list[str]) -> tuple[int, str]:
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        code = main(argv)
    return code, buf.getvalue()


def _cells(out_dir: Path) -> list[dict]:
    return json.loads((out_dir / "operability.json").read_text())["cells"]


@pytest.fixture(scope="module")
def cluster():
    """One 2-worker LocalCluster (127.0.0.1) shared by the tests that only need a cluster."""
    ex = DaskExecutor(n_workers=2)
    try:
        ex.start()
        yield ex
    finally:
        ex.close()


@pytest.fixture(scope="module")
def reference(cluster, tmp_path_factory):
    """The small grid on the 2-worker LocalCluster: (output dir, result JSON)."""
    out = tmp_path_factory.mktemp("op_ref")
    assert op_command.run(_parse(GRID + ["--out", str(out)]), executor=cluster) == 0
    return out, json.loads((out / "operability.json").read_text())


def test_explicit_scheduler_gives_the_same_cells(reference, tmp_path):
    """--scheduler tcp://127.0.0.1:PORT: a scheduler and a 2-process worker started here, stopped at the end
    (the grid's first row: its cells are the whole grid's)."""
    with run_process(python_cmd("-m", "distributed.cli.dask_scheduler", "--host", "127.0.0.1", "--port", "0",
                                "--no-dashboard", "--dashboard-address", "127.0.0.1:0"),   # its HTTP endpoint: loopback too
                     r"Scheduler at:\s+(tcp://127\.0\.0\.1:\d+)", start_timeout=60.0, stop_timeout=10.0) as sched:
        addr = sched.match.group(1)
        with run_process(python_cmd("-m", "distributed.cli.dask_worker", addr, "--nworkers", "2", "--nthreads", "1",
                                    "--host", "127.0.0.1", "--no-dashboard"),
                         r"Registered to", start_timeout=60.0, stop_timeout=15.0) as workers:
            deadline = time.monotonic() + 60.0
            while sum("Registered to" in ln for ln in workers.lines) < 2 and time.monotonic() < deadline:
                time.sleep(0.1)
            code, text = _cli(["operability", *ROW, "--scheduler", addr, "--out", str(tmp_path)])
            assert code == 0, text
            assert addr in text
    assert not sched.alive() and not workers.alive()
    got = _cells(tmp_path)
    assert len(got) == 2 and got == _row(reference[1]["cells"])


def test_one_worker_gives_the_same_cells_as_two(reference, tmp_path):
    """The command's own LocalCluster with one worker: every figure of every cell identical (not just close)."""
    code, text = _cli(["operability", *GRID, "--workers", "1", "--out", str(tmp_path)])
    assert code == 0, text
    assert "LocalCluster of 1 processes" in text
    got = _cells(tmp_path)
    assert got == reference[1]["cells"]
    assert len(got) == 4 and all(len(c["per_seed"]) == 2 for c in got)


def test_killed_worker_is_retried_and_the_result_is_complete(cluster, reference, tmp_path):
    """SIGKILL the worker running a task mid-run (it reported its start, not its end: killed as soon as
    this process hears of it, on a machine of any speed): Dask runs the task again and every cell is
    there, unchanged."""
    killed: list[int] = []

    def kill_once(msg: dict) -> None:
        if not killed and msg["done_s"] < msg["total_s"]:
            os.kill(msg["pid"], signal.SIGKILL)   # a worker process of the cluster this test module started
            killed.append(msg["pid"])

    pids = set(cluster.worker_pids().values())
    # the grid's first row in 2 tasks of 2 runs: each a second or more of work
    assert op_command.run(_parse(ROW + ["--batch", "2", "--out", str(tmp_path)]), executor=cluster,
                               on_event=kill_once) == 0
    assert killed and killed[0] in pids
    assert max(cluster.last_attempts.values()) >= 2          # the killed task was started again
    deadline = time.monotonic() + 10.0
    while time.monotonic() < deadline:     # gone (reaped by its nanny), not left running
        try:
            os.kill(killed[0], 0)
        except ProcessLookupError:
            break
        time.sleep(0.1)
    else:
        pytest.fail(f"worker {killed[0]} still there")
    got = _cells(tmp_path)
    assert len(got) == 2 and got == _row(reference[1]["cells"])


@pytest.mark.parametrize("cell,seed", [((0.5, 5.0), 0), ((3.0, 11.0), 1)])
def test_cells_agree_with_hil_sim(reference, capsys, cell, seed):
    """A cell's run equals `hil sim --sea-height H --sea-period T --seed s` within the batch model's tolerance."""
    hs, period = cell
    row = next(r for r in reference[1]["cells"] if r["hs_m"] == hs and r["period_s"] == period)
    run = next(s for s in row["per_seed"] if s["seed"] == seed)
    assert main(["sim", "--sea-height", str(hs), "--sea-period", str(period), "--spectrum", "pm", "--seed", str(seed),
                 "--duration", DURATION_S, "--json", "--no-progress"]) == 0
    sim = json.loads(capsys.readouterr().out)
    for key in ("error_rms_mm", "error_peak_mm", "heave_rms_mm", "error_ratio", "spool_saturated_frac"):
        assert run[key] == pytest.approx(sim[key], rel=1e-4, abs=1e-9), key
    assert run["min_limit_margin"] == pytest.approx(sim["min_limit_margin"], abs=1e-9)
    # and the cell's figures are its seeds' spread
    ratios = [s["error_ratio"] for s in row["per_seed"]]
    assert row["error_ratio_mean"] == pytest.approx(sum(ratios) / 2, rel=1e-12)
    assert (row["error_ratio_min"], row["error_ratio_max"]) == (min(ratios), max(ratios))
    assert row["margin_q3_m_min"] == min(s["min_limit_margin"][2] for s in row["per_seed"])


def _expected_boundary(rows: list[dict]) -> set:
    """Edges between an operable and a non-operable neighbour, from the CSV alone (uniform-spaced test grid)."""
    hs = sorted({float(r["hs_m"]) for r in rows})
    ts = sorted({float(r["period_s"]) for r in rows})
    ok = {(float(r["hs_m"]), float(r["period_s"])): r["operable"] == "1" for r in rows}
    dh, dt = hs[1] - hs[0], ts[1] - ts[0]
    out = set()
    for h in hs:
        for t in ts:
            if (h + dh, t) in ok and ok[(h, t)] != ok[(h + dh, t)]:
                out.add(((t - dt / 2, h + dh / 2), (t + dt / 2, h + dh / 2)))
            if (h, t + dt) in ok and ok[(h, t)] != ok[(h, t + dt)]:
                out.add(((t + dt / 2, h - dh / 2), (t + dt / 2, h + dh / 2)))
    return {tuple((round(x, 9), round(y, 9)) for x, y in seg) for seg in out}


def test_csv_json_png_and_the_boundary_matches_the_csv(reference, tmp_path):
    out, result = reference
    rows = list(csv.DictReader(open(out / "operability.csv", encoding="utf-8")))
    assert [tuple(rows[0])] == [op.CSV_COLUMNS] and len(rows) == 4
    assert (out / "operability.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    for r, c in zip(rows, result["cells"]):
        assert float(r["error_ratio_mean"]) == pytest.approx(c["error_ratio_mean"], rel=1e-8)
        assert r["operable"] == ("1" if c["operable"] else "0")
    # judge the same runs with a threshold between the cells' error ratios: a boundary must appear
    ratios = sorted(c["error_ratio_mean"] for c in result["cells"])
    crit = op.Criteria(max_error_ratio=0.5 * (ratios[1] + ratios[2]), min_margin=(0.0, 0.0, 0.0), max_saturation=1.0)
    g = result["grid"]
    runs = [s for c in result["cells"] for s in c["per_seed"]]
    res2 = dict(result, cells=op.cell_rows(g["hs_m"], g["period_s"], g["spectrum"], g["seeds"], runs, crit),
                criteria={"max_error_ratio": crit.max_error_ratio, "min_margin": list(crit.min_margin),
                          "max_saturation": crit.max_saturation})
    op_out.write_outputs(tmp_path, res2)
    rows2 = list(csv.DictReader(open(tmp_path / "operability.csv", encoding="utf-8")))
    assert sorted(r["operable"] for r in rows2) == ["0", "0", "1", "1"]
    assert all(r["limited_by"] == ("" if r["operable"] == "1" else "error/heave") for r in rows2)
    drawn = {tuple((round(x, 9), round(y, 9)) for x, y in seg) for seg in res2["boundary"]}
    assert drawn and drawn == _expected_boundary(rows2)
    assert json.loads((tmp_path / "operability.json").read_text())["boundary"] == [list(map(list, s))
                                                                                 for s in res2["boundary"]]
    # an L-shaped envelope, so that the boundary has edges of both orientations
    res_l = dict(res2, cells=[dict(c, operable=not (c["i_hs"] == 1 and c["i_period"] == 1)) for c in res2["cells"]])
    op_out.write_outputs(tmp_path / "l", res_l)
    rows_l = list(csv.DictReader(open(tmp_path / "l" / "operability.csv", encoding="utf-8")))
    drawn_l = {tuple((round(x, 9), round(y, 9)) for x, y in seg) for seg in res_l["boundary"]}
    assert len(drawn_l) == 2 and drawn_l == _expected_boundary(rows_l)
    # and what the command wrote: the boundary it drew (in its JSON) is its CSV's
    drawn_ref = {tuple((round(x, 9), round(y, 9)) for x, y in seg) for seg in result["boundary"]}
    assert drawn_ref == _expected_boundary(rows)


def test_criteria_options_and_what_limits_a_cell():
    run = {"seed": 0, "error_rms_mm": 1.0, "error_peak_mm": 3.0, "heave_rms_mm": 50.0, "error_ratio": 0.02,
           "min_limit_margin": [0.3, 0.3, 0.004], "final_limit_margin": [0.3, 0.3, 0.01],
           "spool_saturated_frac": 0.02, "spool_saturated_frac_per_valve": [0.0, 0.0, 0.02]}
    row = op.cell_rows([2.0], [8.0], "pm", [0], [run], op.Criteria())[0]
    assert not row["operable"] and row["limited_by"] == "q3 limit; saturation (valve 3)"
    loose = op.Criteria(max_error_ratio=0.05, min_margin=(0.02, 0.02, 0.001), max_saturation=0.05)
    assert op.cell_rows([2.0], [8.0], "pm", [0], [run], loose)[0]["operable"]
    strict = op.Criteria(max_error_ratio=0.01, min_margin=(0.0, 0.0, 0.0), max_saturation=0.05)
    assert op.cell_rows([2.0], [8.0], "pm", [0], [run], strict)[0]["limited_by"] == "error/heave"
    assert op.cell_rows([2.0], [8.0], "pm", [0], [None], loose)[0]["limited_by"].startswith("run failed")
    assert op.parse_grid("0.5:3.0:0.25", "x") == [0.5 + 0.25 * k for k in range(11)]
    assert op.parse_grid("5:13:1", "x") == [float(v) for v in range(5, 14)]
    assert split_batches(297, 2) == [list(range(149)), list(range(149, 297))]
    assert [len(b) for b in split_batches(10, 2, max_batch=3)] == [3, 3, 2, 2]


@pytest.mark.parametrize("argv,field", [
    (["--hs", "3:1:0.5"], "operability.hs"), (["--period", "0,5"], "operability.period"),
    (["--seeds", "0"], "operability.seeds"), (["--scheduler", "127.0.0.1:8786"], "executor.scheduler"),
    (["--hs", "a,b"], "operability.hs"),
])
def test_bad_options_exit_2_naming_the_field(argv, field, capsys, tmp_path):
    assert main(["operability", *argv, "--out", str(tmp_path), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and field in err


def _same_figures(a: dict, b: dict) -> bool:
    wall = ("realtime_factor", "wall_s")
    return {k: v for k, v in a.items() if k not in wall} == {k: v for k, v in b.items() if k not in wall}


def test_tune_evaluations_on_the_dask_executor_match_vector(cluster):
    """hil tune --backend dask (here --scheduler: the module's cluster): the same summaries as the default
    vector backend, and run_sim's for the held-out runs."""
    cfgs = [load_config(overrides={"sim": {"duration_s": 1.0, "seed": s}, "controller": {"kp_task_1_s": kp}})
            for s, kp in ((1, 5.0), (2, 8.0), (3, 3.0))]
    with tune.Evaluator("vector", workers=1) as ev:
        vec = ev.run(cfgs)
        ref = ev.run(cfgs, backend="process")
    with tune.Evaluator("dask", workers=2, scheduler=cluster.cluster.scheduler_address) as ev:
        got = ev.run(cfgs)
        held = ev.run(cfgs, backend="process")
    assert len(got) == 3 and all(_same_figures(a, b) for a, b in zip(got, vec))
    assert all(_same_figures(a, b) for a, b in zip(held, ref))
    assert all(math.isfinite(s["error_ratio"]) for s in vec)
