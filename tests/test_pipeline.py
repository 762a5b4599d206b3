"""The main job: ``rpt-torchrl pipeline --preset tiny`` end to end, and its resumption."""

import json
import os
import pathlib
import subprocess
import sys

import pytest
import torch

from rpt_torchrl.cli import main

EXPERIMENTS = pathlib.Path(__file__).parents[1] / "experiments"


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("pipeline") / "pipe"
    assert main(["pipeline", "--preset", "tiny", "--out", str(out), "--quiet"]) == 0
    return out


@pytest.mark.slow
def test_tiny_pipeline_runs_reports_and_resumes(tiny_run, capsys):
    out = tiny_run
    report = json.loads((out / "report.json").read_text())
    assert set(report["success_rate"]) == {"rpt", "scratch"}
    for r in report["success_rate"].values():
        assert r["episodes"] == 6 and r["ci95"][0] <= r["rate"] <= r["ci95"][1]
    assert report["eval_seeds"][0] >= 1_000_000 and report["demos"] == 5
    assert "CPU cores" in report["machine"] and report["command"].startswith("rpt-torchrl pipeline --preset tiny")
    assert report["total_seconds"] == pytest.approx(sum(t["seconds"] for t in report["timings"].values()), abs=0.5)
    val = report["pretrain"]["validation"]
    assert val["masked_loss"] < val["mean_baseline"]
    for name in ("rpt", "scratch"):
        importance = report["input_importance"][name]
        assert importance["intact"] == pytest.approx(report["finetune"][name]["validation"]["bc_loss"], rel=1e-4)
        assert set(importance) >= {"camera hand", "camera left", "camera right", "state", "past actions"}
    assert "Held-out BC loss with one input swapped" in (out / "report.md").read_text()
    for name in ("report.md", "success.png", "pretrain/curves.png", "finetune_rpt/curves.png", "eval_rpt/episode_0000.gif"):
        assert (out / name).exists(), name
    capsys.readouterr()
    # a second run finds every stage done
    assert main(["pipeline", "--preset", "tiny", "--out", str(out), "--quiet"]) == 0
    again = json.loads((out / "report.json").read_text())
    assert again["success_rate"] == report["success_rate"]
    assert all(again["timings"][s]["skipped"] for s in ("collect pick", "vision (MAE)", "encode pick", "pretrain",
                                                      "finetune rpt", "evaluate rpt"))
    assert again["total_seconds"] == pytest.approx(report["total_seconds"], rel=0.05)  # earlier times kept
    # the same --out with other settings is refused
    assert main(["pipeline", "--preset", "tiny", "--out", str(out), "--seed", "1", "--quiet"]) == 2


def _experiment(script: str, base: pathlib.Path, tmp: pathlib.Path, *args: str) -> dict:
    work, results = tmp / "work", tmp / "results"
    command = [sys.executable, str(EXPERIMENTS / script), "--base", str(base), "--work", str(work),
               "--results", str(results), "--eval-episodes", "2", "--epochs", "2", *args]
    done = subprocess.run(command, capture_output=True, text=True, env={**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")})
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    return {"work": work, "results": results, "stdout": done.stdout}


@pytest.mark.slow
def test_sample_complexity_experiment_on_the_tiny_run(tiny_run, tmp_path):
    ran = _experiment("sample_complexity.py", tiny_run, tmp_path, "--demos", "2", "4")
    table = json.loads((ran["results"] / "pick" / "table.json").read_text())
    assert [(r["init"], r["demos"]) for r in table["rows"]] == [("rpt", 2), ("scratch", 2), ("rpt", 4), ("scratch", 4)]
    for row in table["rows"]:
        assert row["episodes"] == 2 and row["train_episodes"] == row["demos"]
        assert row["eval_seeds"][0] >= 1_000_000
    # 2 demos get twice the epochs of 4: the same gradient steps per point, about
    steps = {(r["init"], r["demos"]): r["finetune_steps"] for r in table["rows"]}
    assert abs(steps["rpt", 2] - steps["rpt", 4]) <= 0.5 * steps["rpt", 4]
    assert (ran["results"] / "pick" / "success.png").exists()
    assert "rpt-torchrl evaluate" in (ran["results"] / "pick" / "table.md").read_text()
    # a rerun finds every point done and trains nothing
    again = _experiment("sample_complexity.py", tiny_run, tmp_path, "--demos", "2", "4")
    assert not [line for line in again["stdout"].splitlines() if line.startswith("[") and "rpt-torchrl" in line]


@pytest.mark.slow
def test_pretrain_variant_and_finetune_mode_experiments_on_the_tiny_run(tiny_run, tmp_path):
    ran = _experiment("pretrain_variants.py", tiny_run, tmp_path / "variants", "--study", "custom",
                      "--variants", "masking=causal", "mask_ratio_range=0.4,0.9", "--demos", "3",
                      "--pretrain-epochs", "1")
    # 3 demos is not the tiny run's 5: the points and the table say so, the pre-training is shared
    rows = json.loads((ran["results"] / "custom_pick_3" / "table.json").read_text())["rows"]
    assert [r["variant"] for r in rows] == ["masking=causal", "mask_ratio_range=0.4,0.9"]
    assert all(r["train_episodes"] == 3 for r in rows)
    assert (ran["work"] / "custom" / "masking-causal" / "pick_3" / "eval" / "results.json").exists()
    from rpt_torchrl.train.checkpoint import load_checkpoint

    variant = ran["work"] / "custom" / "mask_ratio_range-0.4-0.9" / "pretrain" / "checkpoint.pt"
    config = load_checkpoint(variant, kind="pretrain")["model_config"]
    assert tuple(config["mask_ratio_range"]) == (0.4, 0.9) and config["masking"] == "token"
    assert config["context_length"] == 4  # the tiny preset's trunk, not RPTConfig's default
    modes = _experiment("finetune_modes.py", tiny_run, tmp_path / "modes", "--modes", "head", "1", "--demos", "3")
    rows = json.loads((modes["results"] / "pick" / "table.json").read_text())["rows"]
    assert [r["mode"] for r in rows] == ["linear probe", "last 1 block(s)"]


@pytest.mark.slow
def test_privileged_position_diagnostic_on_the_tiny_run(tiny_run, tmp_path):
    ran = _experiment("privileged_position.py", tiny_run, tmp_path, "--camera", "right", "--demos", "3")
    rows = json.loads((ran["results"] / "pick" / "table.json").read_text())["rows"]
    assert [(r["actor"], r["demos"]) for r in rows] == [("scratch, vision only", 5),
                                                        ("scratch, true position in `right`", 3)]
    assert rows[1]["episodes"] == 2 and rows[1]["train_episodes"] == 3
    # the right camera's slot holds the standardized target position, the other cameras are untouched
    from tensordict import TensorDict

    sys.path.insert(0, str(EXPERIMENTS))
    from privileged_position import target_position

    encoded = ran["work"] / "pick" / "encoded" / "pick"
    latents = TensorDict.load_memmap(encoded / "data-0").get(("observation", "latent"))
    original = TensorDict.load_memmap(tiny_run / "encoded" / "pick" / "data-0").get(("observation", "latent"))
    raw = TensorDict.load_memmap(tiny_run / "data" / "pick" / "data-0")
    statistics = torch.load(ran["work"] / "pick" / "position_statistics.pt")
    expected = (target_position(raw) - statistics[0]) / statistics[1]
    assert torch.allclose(latents[:, 2, :3], expected[:, 0:1].expand(-1, 3), atol=1e-5)
    assert torch.equal(latents[:, :2], original[:, :2])


@pytest.mark.slow
def test_vision_pooling_experiment_on_the_tiny_run(tiny_run, tmp_path):
    ran = _experiment("vision_pooling.py", tiny_run, tmp_path, "--pools", "keypoints", "mean",
                      "--inits", "scratch", "rpt")
    rows = json.loads((ran["results"] / "pick" / "table.json").read_text())["rows"]
    assert [(r["pool"], r["init"]) for r in rows] == [("keypoints", "scratch"), ("keypoints", "rpt"),
                                                      ("mean", "scratch"), ("mean", "rpt")]
    assert all(r["episodes"] == 2 and r["train_episodes"] == 5 for r in rows)
    # the base run's pooling trains on the base run's encoding and pre-training; the other is encoded and
    # pre-trained again, with the same encoder file
    from rpt_torchrl.train.checkpoint import load_checkpoint

    def trained_on(pool, init):
        payload = load_checkpoint(ran["work"] / "pick" / pool / init / "finetune", kind="finetune")
        return [pathlib.Path(p).resolve() for p in payload["data"]["paths"]]

    assert trained_on("keypoints", "scratch") == [(tiny_run / "encoded" / "pick").resolve()]
    assert trained_on("mean", "rpt") == [(ran["work"] / "pick" / "mean" / "encoded" / "pick").resolve()]
    meta = json.loads((ran["work"] / "pick" / "mean" / "encoded" / "pick" / "meta.json").read_text())
    base = json.loads((tiny_run / "encoded" / "pick" / "meta.json").read_text())
    assert meta["encoder"]["pool"] == "mean" and base["encoder"]["pool"] == "keypoints"
    assert meta["encoder"]["sha256"] == base["encoder"]["sha256"] and meta["latent_dim"] * 2 == base["latent_dim"]
    pretrain = load_checkpoint(ran["work"] / "pick" / "mean" / "pretrain" / "checkpoint.pt", kind="pretrain")
    assert pretrain["model_config"]["latent_dim"] == meta["latent_dim"]
