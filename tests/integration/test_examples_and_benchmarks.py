"""The examples and benchmarks run, small, in the test suite (STYLE: no check CI never runs)."""

import json

import numpy as np
import pytest

from lumenpose.sensors.paper_tables import PSD_TABLE5_MM


def test_reproduce_ccd_paper_matches_tables(script, tmp_path, capsys):
    mod = script("examples/reproduce_ccd_paper.py")
    out = tmp_path / "ccd.json"
    assert mod.main(["--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["table5"]["all_match"] is True
    assert max(r["max_abs_diff_mm"] for r in doc["table3"]) < 0.011
    assert doc["figure4"]["closest_mm"] == pytest.approx(300.0, abs=0.2)
    paper, ours = doc["tables7_8"]["paper"], doc["tables7_8"]["ours_printed_grid"]
    for k in paper:
        assert ours[k][0] <= paper[k][0]  # max error as small as the paper's or smaller
    assert "Table 6" in capsys.readouterr().out


def test_reproduce_psd_paper_runs_and_pnp_error_is_the_papers_order(script, tmp_path):
    mod = script("examples/reproduce_psd_paper.py")
    out = tmp_path / "psd.json"
    assert mod.main(["--trials", "4", "--json", str(out)]) == 0
    rows = {r["key"]: r for r in json.loads(out.read_text())["rows"]}
    assert json.loads(out.read_text())["precision_10ms_mm"] == pytest.approx(5.9, abs=0.05)
    # 10 ms noise alone explains the 4-emitter figure (paper mean 48.7 mm)
    assert 0.5 * PSD_TABLE5_MM[0] < rows["pnp4"]["A_10ms"][0] < 2.0 * PSD_TABLE5_MM[0]
    # one emitter with known rotation and height: noise-only error ~ sqrt(pi/2) * 2.4 mm
    assert 2.0 < rows["one_2"]["A_10ms"][0] < 4.5
    # known height beats computed height (Table 3's pattern)
    assert rows["two_24_known"]["A_10ms"][0] < rows["two_24_calc"]["A_10ms"][0]


def test_snapshot_benchmark_small_run_ml_is_efficient_and_rodrigues_is_not(script):
    mod = script("benchmarks/snapshot_accuracy.py")
    rng = np.random.default_rng(7)
    from lumenpose.sensors.layouts import ccd_paper_anchors
    from lumenpose.sensors.lccd import LinearCcdSensor
    from lumenpose.sensors.paper_tables import ccd_pose_set

    res = mod.ccd_point(
        LinearCcdSensor.paper(), False, *ccd_pose_set(6), ccd_paper_anchors(), 1e-6, 60, rng
    )
    assert 0.75 < res["ml"]["pos_ratio"] < 1.25
    assert res["rodrigues"]["pos_ratio"] > 1.5 * res["ml"]["pos_ratio"]
    psd = mod.psd_block(3, rng)
    assert psd["positions"] > 5 and 0.6 < psd["pos_ratio"] < 1.4


def test_fusion_demo_prints_the_table_and_writes_tum(script, tmp_path, capsys):
    mod = script("examples/fusion_demo.py")
    assert mod.main(["--duration", "5", "--sensor", "psd", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "batch" in out and "sequential snapshot" in out
    assert len(list(tmp_path.glob("*.tum"))) == 4


@pytest.mark.long  # ~7 s of CPU: make test-long (make test stays in 4 min)
def test_fusion_accuracy_benchmark_small(script):
    mod = script("benchmarks/fusion_accuracy.py")
    res = mod.run_scenario("walk", "psd", 6.0, estimators=("snapshot", "ekf", "batch"))
    rows = {r["estimator"]: r for r in res["rows"]}
    assert rows["batch"]["pos_ratio_crb"] < 1.5
    assert rows["ekf"]["pos_rmse_mm"] < rows["snapshot"]["pos_rmse_mm"] / 10
    assert 2.0 < rows["ekf"]["nees"] < 12.0


@pytest.mark.long  # a benchmark's table, 8-10 s each: make test-long (CI runs it)
@pytest.mark.parametrize("sensor", ["ccd", "lighthouse"])
def test_fusion_accuracy_several_sensors_the_tag_carries_the_outages(script, sensor):
    """Table 4 small: with the optical sensor out of view 2 s in every 6, the UWB tag
    bounds the smoother's worst error (the optical sensor alone drifts through the
    outage), the fused batch stays within twice its CRB, and ranges alone start nothing."""
    mod = script("benchmarks/fusion_accuracy.py")
    rows = {r["case"]: r for r in mod.run_multi(8.0, sensors=(sensor,))}
    alone, fused = rows[f"{sensor} alone"], rows[f"{sensor} + uwb"]
    assert fused["batch_max_mm"] < 0.5 * alone["batch_max_mm"]
    assert fused["batch_rmse_mm"] < alone["batch_rmse_mm"]
    assert fused["ekf_rmse_mm"] < 1.1 * alone["ekf_rmse_mm"]
    assert fused["batch_rmse_mm"] < 2.0 * fused["crb_fused_mm"]
    assert np.isnan(rows["uwb alone"]["ekf_rmse_mm"])


def test_fusion_speed_benchmark_small_builtin_factor_is_exact(script):
    """The speed benchmark's parts run (their timings are the benchmark's to report): the
    built-in CCD factor reaches the Python CustomFactor's optimum."""
    mod = script("benchmarks/fusion_speed.py")
    cb = mod.custom_vs_builtin(1.5)
    assert cb["builtin"]["error_final"] == pytest.approx(cb["custom"]["error_final"], rel=1e-6)
    mod.filterpy_plain_update(500)
    assert mod.update_costs(500)["rows"] == 2


@pytest.mark.long  # ~4 s of CPU: make test-long (make test stays in 4 min)
def test_raw_signal_benchmarks_small(script):
    cc = script("benchmarks/ccd_centroid.py")
    res = cc.run(n_lines=150, spots=(7_000, 100_000), widths=(2.0,))
    rows = {(r["spot_e"], r["method"]): r for r in res["rows"]}
    assert rows[(100_000, "centroid")]["ratio_crb"] < 2.0
    assert rows[(7_000, "centroid")]["default"]
    pp = script("benchmarks/psd_precision.py")
    rng = np.random.default_rng(0)
    from lumenpose.sensors.psd_signal import PsdNoise

    rows = {r["window_ms"]: r for r in pp.vs_integration((10, 100), 3.0, rng, PsdNoise())}
    assert rows[10]["a_mean_mm"] == pytest.approx(5.9, rel=0.2)  # tuned to the paper
    assert rows[100]["a_mean_mm"] == pytest.approx(rows[10]["a_mean_mm"] / np.sqrt(10), rel=0.3)
    dist = pp.vs_distance([565.0, 1130.0], rng, PsdNoise(), 1.0)
    assert dist[1]["ratio"] == pytest.approx(4.0, rel=0.25)  # precision falls with d^2


def test_device_stream_example_fuses_what_the_front_ends_make(script, tmp_path, capsys):
    mod = script("examples/device_stream.py")
    out = tmp_path / "psd.lpf"
    assert mod.main(["--sensor", "psd", "--duration", "2", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "0 CRC errors, 0 refused" in text and out.stat().st_size > 100_000
    rmse_mm = float(text.split("EKF on the device's records: ")[1].split(" mm")[0])
    assert rmse_mm < 5.0


def test_transport_benchmark_runs_as_make_bench_runs_it(tmp_path):
    """``python benchmarks/transport.py`` as a script, from another folder and without
    PYTHONPATH, as ``make bench`` runs it: it finds the installed package and its own
    ``_common``. The benchmark itself spawns processes for minutes: it runs here as far
    as its argument parser."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    path = Path(__file__).resolve().parents[2] / "benchmarks" / "transport.py"
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    out = subprocess.run(
        [sys.executable, str(path), "--help"],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    assert "--rounds" in out.stdout


def test_benchmarks_readme_is_what_the_results_give(script):
    """benchmarks/README.md is generated from benchmarks/results/ (report.py): a results
    file rerun without regenerating it fails here."""
    assert script("benchmarks/report.py").main(["--check"]) == 0


@pytest.mark.long  # processes for ~20 s: make test-long
def test_faults_benchmark_small_one_message_attacks(script):
    """One live cell of the faults benchmark (a real node process, 6 s): the node stays up,
    publishes no non-finite pose, counts the ten attacks, and its poses stay on the truth."""
    mod = script("benchmarks/faults.py")
    r = mod.run_cell("one-message attacks", 6.0)
    assert r["node_alive"] and r["exit_code"] == 0 and r["nonfinite_poses"] == 0
    st = r["status"]
    assert st["refused_payloads"] == 5 and st["refused_records"] == 5
    assert st["imu_out_of_range"] == 2 and st["estimator_failures"] == 0
    assert st["resets"] == 0 and r["outage_s"] < 0.5  # no restart: scheduling gaps only
    # on the truth: a busy machine can hold the IMU back past imu_gap_s (the node runs with
    # --reorder-ms 0), and the pose published meanwhile is the hold's (12 mm seen once,
    # corrected by the replay when the samples come); the track itself is sub-mm
    assert r["pos_rmse_mm"] < 1.0 and r["pos_max_mm"] < 20.0


def test_lighthouse_benchmark_says_where_it_looked(script, tmp_path, capsys):
    """Without the dataset it names the folder and exits 2; a folder without the logs
    runs nothing (the dataset is read where it is, never shipped)."""
    mod = script("benchmarks/lighthouse.py")
    assert mod.main(["--data", str(tmp_path / "absent"), "--no-write"]) == 2
    assert "no dataset at" in capsys.readouterr().out
    real = ["--parts", "real", "--no-write", "--out", str(tmp_path)]
    assert mod.main(["--data", str(tmp_path), *real]) == 0


@pytest.mark.long  # the exported tree compiles its kernels afresh: ~1 min
def test_speed_ab_times_two_trees_each_on_its_own_code(script, tmp_path):
    """The A/B's parts: a commit exported and linked as a package, each tree's probe run
    in a subprocess imports that tree's own code (checked by path) and times the case."""
    mod = script("benchmarks/speed_ab.py")
    other = mod._export("HEAD", tmp_path / "b")
    here = mod._probe(mod._linked_tree(mod.ROOT, tmp_path / "a"), ["ekf psd"], 1.0)
    there = mod._probe(mod._linked_tree(other, tmp_path / "b" / "pkg"), ["ekf psd"], 1.0)
    assert here["where"] == str(mod.ROOT) and there["where"] == str(other.resolve())
    assert 0 < here["ekf psd"] < 60 and 0 < there["ekf psd"] < 60
