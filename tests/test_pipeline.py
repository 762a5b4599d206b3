"""The main job: ``rpt-torchrl pipeline --preset tiny`` end to end, and its resumption."""

import json

import pytest

from rpt_torchrl.cli import main


@pytest.mark.slow
def test_tiny_pipeline_runs_reports_and_resumes(tmp_path, capsys):
    out = tmp_path / "pipe"
    assert main(["pipeline", "--preset", "tiny", "--out", str(out), "--quiet"]) == 0
    report = json.loads((out / "report.json").read_text())
    assert set(report["success_rate"]) == {"rpt", "scratch"}
    for r in report["success_rate"].values():
        assert r["episodes"] == 6 and r["ci95"][0] <= r["rate"] <= r["ci95"][1]
    assert report["eval_seeds"][0] >= 1_000_000 and report["demos"] == 5
    val = report["pretrain"]["validation"]
    assert val["masked_loss"] < val["mean_baseline"]
    for name in ("report.md", "success.png", "pretrain/curves.png", "finetune_rpt/curves.png", "eval_rpt/episode_0000.gif"):
        assert (out / name).exists(), name
    capsys.readouterr()
    # a second run finds every stage done
    assert main(["pipeline", "--preset", "tiny", "--out", str(out), "--quiet"]) == 0
    again = json.loads((out / "report.json").read_text())
    assert again["success_rate"] == report["success_rate"]
    assert all(again["timings"][s]["skipped"] for s in ("collect pick", "vision (MAE)", "evaluate rpt"))
    # the same --out with other settings is refused
    assert main(["pipeline", "--preset", "tiny", "--out", str(out), "--seed", "1", "--quiet"]) == 2
