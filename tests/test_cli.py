"""The `phtrack` commands as a user runs them: law-check and the paper case study."""

from __future__ import annotations

import csv
import json
import subprocess

import pytest

from conftest import PHTRACK, ROOT, SHARED_VECTORS


def phtrack(*args, timeout=120, cwd=ROOT):
    return subprocess.run([*PHTRACK, *args], capture_output=True, text=True, cwd=cwd, timeout=timeout)


def test_law_check_passes_on_the_shared_vectors():
    r = phtrack("law-check", str(SHARED_VECTORS))
    assert r.returncode == 0, r.stderr
    assert "100 cases match" in r.stdout


def test_law_check_names_the_worst_case(tmp_path):
    doc = json.loads(SHARED_VECTORS.read_text())
    doc["cases"][7]["tau_c"][1] *= 1 + 1e-6
    doc["cases"][3]["z3_dot"][0] *= 1 + 1e-8
    p = tmp_path / "v.json"
    p.write_text(json.dumps(doc))
    r = phtrack("law-check", str(p))
    assert r.returncode == 1
    assert "2 of 100 cases" in r.stderr and "worst case 7 (tau_c)" in r.stderr


def test_law_check_emit_without_expected_values(tmp_path):
    doc = json.loads(SHARED_VECTORS.read_text())
    for c in doc["cases"]:
        del c["tau_c"], c["z3_dot"]
    p = tmp_path / "inputs.json"
    p.write_text(json.dumps(doc))
    r = phtrack("law-check", "--emit", str(p))
    assert r.returncode == 0, r.stderr
    lines = [json.loads(line) for line in r.stdout.splitlines()]
    want = json.loads(SHARED_VECTORS.read_text())["cases"]
    assert [x["case"] for x in lines] == list(range(100))
    for got, w in zip(lines, want):
        assert got["tau_c"] == pytest.approx(w["tau_c"], rel=1e-9)
        assert got["z3_dot"] == pytest.approx(w["z3_dot"], rel=1e-9)
    # without --emit there is nothing to compare: that is not a pass
    assert phtrack("law-check", str(p)).returncode == 1


@pytest.mark.parametrize(
    "content, fragment",
    [("{", "not valid JSON"), ('{"cases": 3}', "list 'cases'"), ('{"cases": [{"eta": [0, 0]}]}', "case 0: missing"),
     ('{"cases": [{"eta": [0,0,"x"], "nu": [0,0,0], "z3": [0,0,0], "ref_pos": [0,0,0], "ref_vel": [0,0,0], "ref_acc": [0,0,0]}]}', "'eta' must be")],
)
def test_law_check_malformed_file(tmp_path, content, fragment):
    p = tmp_path / "bad.json"
    p.write_text(content)
    r = phtrack("law-check", str(p))
    assert r.returncode == 2 and fragment in r.stderr and "Traceback" not in r.stderr


def test_paper_case_study_writes_figures_table_and_summary(tmp_path):
    # `phtrack paper` as README gives it (its inline commands' test leaves it to this one): into out/paper of the
    # current directory
    out = tmp_path / "out" / "paper"
    r = phtrack("paper", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    for dof in ("surge", "sway", "yaw"):
        assert dof in r.stdout
    pngs = sorted(p.name for p in out.glob("*.png"))
    assert len(pngs) == 7 and pngs[0].startswith("fig1") and pngs[-1].startswith("fig7")
    for p in out.glob("*.png"):
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 10_000
    summary = json.loads((out / "summary.json").read_text())
    assert summary["diverged"] is False and summary["wall_s"] > 0
    for dof in ("surge", "sway", "yaw"):
        d = summary["dof"][dof]
        assert set(d) >= {"max_abs_error", "rms_error", "final_error", "peak_force"}
        # tracked: errors after the current is on stay within 2x the measured worst (5.82e-05 m, surge;
        # deterministic), and the integral action removes them by the end
        assert d["max_abs_error"] < 1.2e-4 and d["rms_error"] <= d["max_abs_error"]
        assert abs(d["final_error"]) < 1e-6
        assert d["peak_force"] > 1.0
    with (out / "timeseries.csv").open() as f:
        rows = list(csv.reader(f))
    assert rows[0][:4] == ["t", "N", "E", "psi"] and len(rows) == 120_001 + 1


def test_paper_below_the_minimum_rate_warns_and_fails(tmp_path):
    r = phtrack("paper", "--out", str(tmp_path / "slow"), "--rate", "300")
    assert r.returncode == 1
    assert "below the minimum stable rate (352 Hz)" in r.stderr and "DIVERGED" in r.stdout
