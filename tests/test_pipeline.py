"""The main job: ``rpt-torchrl pipeline --preset tiny`` end to end, and its resumption."""

import json
import math
import os
import pathlib
import subprocess
import sys
import time

import pytest
import torch

from rpt_torchrl.cli import main
from rpt_torchrl.peers import PEER_CONFIGS, STEP_BUDGETS

EXPERIMENTS = pathlib.Path(__file__).parents[1] / "experiments"


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("pipeline") / "pipe"
    assert main(["pipeline", "--preset", "tiny", "--out", str(out), "--quiet", *ALL_ARMS]) == 0
    return out


ALL_ARMS = ("--arms", "rpt", "scratch", "act", "diffusion")


@pytest.mark.slow
def test_tiny_pipeline_runs_reports_and_resumes(tiny_run, capsys):
    out = tiny_run
    report = json.loads((out / "report.json").read_text())
    assert report["arms"] == ["rpt", "scratch", "act", "diffusion"] and set(report["success_rate"]) == set(report["arms"])
    for peer in ("act", "diffusion"):
        assert json.loads((out / f"eval_{peer}" / "results.json").read_text())["method"] == peer
        assert report["finetune"][peer]["finished"]
        # the peer's architecture is part of its stage: a changed default is a new stage, not a done one
        recorded = json.loads((out / f"finetune_{peer}" / "stage.json").read_text())["settings"]["peer_config"]
        assert recorded == PEER_CONFIGS[peer]().to_dict()
    # a peer trains its budget search's multiple of the RPT arms' steps: the diffusion policy 16x ACT's
    steps = {name: report["finetune"][name]["step"] for name in report["arms"]}
    assert steps["diffusion"] == STEP_BUDGETS["diffusion"] * steps["act"] and STEP_BUDGETS["diffusion"] == 16
    assert report["step_budgets"] == {"diffusion": 16} and "--diffusion-budget" not in report["command"]
    assert "- diffusion: 16× the other arms' fine-tuning steps" in (out / "report.md").read_text()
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
    for name in ("report.md", "success.png", "pretrain/curves.png", "finetune_rpt/curves.png"):
        assert (out / name).exists(), name
    result = json.loads((out / "eval_rpt" / "results.json").read_text())
    assert [pathlib.Path(v).name for v in result["videos"]] == expected_videos(result["per_episode"], 2)
    assert all(pathlib.Path(v).exists() for v in result["videos"])
    capsys.readouterr()
    # a second run finds every stage done
    assert main(["pipeline", "--preset", "tiny", "--out", str(out), "--quiet", *ALL_ARMS]) == 0
    again = json.loads((out / "report.json").read_text())
    assert again["success_rate"] == report["success_rate"]
    assert all(again["timings"][s]["skipped"] for s in ("collect pick", "vision (MAE)", "encode pick", "pretrain",
                                                      "finetune rpt", "evaluate rpt", "finetune act",
                                                      "evaluate diffusion"))
    assert again["total_seconds"] == pytest.approx(report["total_seconds"], rel=0.05)  # earlier times kept
    # the same --out with other settings is refused
    assert main(["pipeline", "--preset", "tiny", "--out", str(out), "--seed", "1", "--quiet"]) == 2
    # so is a diffusion arm at other steps than its finished stage's, before anything is trained
    capsys.readouterr()
    assert main(["pipeline", "--preset", "tiny", "--out", str(out), "--quiet", *ALL_ARMS, "--diffusion-budget", "1"]) == 2
    assert "finetune diffusion" in capsys.readouterr().err
    assert json.loads((out / "report.json").read_text())["success_rate"] == report["success_rate"]  # nothing lost


def test_a_step_budget_must_be_a_positive_whole_number(tmp_path, capsys):
    assert main(["pipeline", "--preset", "tiny", "--out", str(tmp_path / "p"), "--diffusion-budget", "0"]) == 2
    err = capsys.readouterr().err.strip()
    assert "--diffusion-budget" in err and "at least 1" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "p").exists()  # refused before anything was written


def expected_videos(per_episode, n):
    """The GIF names evaluation keeps: the first ``n`` successes, topped up with the first failures."""
    wins = [r["episode"] for r in per_episode if r["success"]][:n]
    losses = [r["episode"] for r in per_episode if not r["success"]][:n - len(wins)]
    return [f"episode_{e:04d}_success.gif" for e in wins] + [f"episode_{e:04d}_failure.gif" for e in losses]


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
    assert [(r["arm"], r["demos"]) for r in table["rows"]] == [("rpt", 2), ("scratch", 2), ("rpt", 4), ("scratch", 4)]
    for row in table["rows"]:
        assert row["episodes"] == 2 and row["seeds"] == 1 and row["ci95"][0] <= row["rate"] <= row["ci95"][1]
    assert [d["arms"] for d in table["differences"]] == ["rpt - scratch"] * 2
    # 2 demos get twice the epochs of 4: the same gradient steps per point, about
    work = ran["work"] / "pick"
    steps = {n: json.loads((work / n / "finetune" / "summary.json").read_text())["step"] for n in ("rpt_2", "rpt_4")}
    assert abs(steps["rpt_2"] - steps["rpt_4"]) <= 0.5 * steps["rpt_4"]
    for name in ("rpt_2", "scratch_4"):
        result = json.loads((work / name / "eval" / "results.json").read_text())
        assert result["train_demos"] == int(name[-1]) and result["seeds"][0] >= 1_000_000
    assert (ran["results"] / "pick" / "success.png").exists()
    assert "rpt-torchrl evaluate" in (ran["results"] / "pick" / "table.md").read_text()
    # a rerun finds every point done and trains nothing
    again = _experiment("sample_complexity.py", tiny_run, tmp_path, "--demos", "2", "4")
    assert not [line for line in again["stdout"].splitlines() if line.startswith("[") and "rpt-torchrl" in line]
    # a point is reused only with the settings it was made with: at --demos 2 alone the 2-demo points'
    # epochs are no longer scaled up to 4 demos' steps, so rpt_2 (4 epochs) is refused in one line
    refused = subprocess.run([sys.executable, str(EXPERIMENTS / "sample_complexity.py"), "--base", str(tiny_run),
                              "--work", str(tmp_path / "work"), "--results", str(tmp_path / "results"), "--demos", "2",
                              "--epochs", "2", "--eval-episodes", "2", "--dry-run"], capture_output=True, text=True)
    assert refused.returncode == 1 and "epochs: recorded 4, asked 2" in refused.stderr, refused.stderr[-2000:]
    # a peer arm and a second training seed: points pooled over seeds, the first seed's rpt point reused
    # (--epochs 4 at 2 demos: the steps rpt_2 was trained for)
    more = _experiment("sample_complexity.py", tiny_run, tmp_path, "--demos", "2", "--arms", "rpt", "act",
                       "--seeds", "0", "1", "--epochs", "4")
    started = [line for line in more["stdout"].splitlines() if line.startswith("[") and "rpt-torchrl finetune" in line]
    assert len(started) == 3 and not any("rpt_2/" in line for line in started)
    table = json.loads((ran["results"] / "pick" / "table.json").read_text())
    assert [(r["arm"], r["seeds"], r["episodes"]) for r in table["rows"]] == [("rpt", 2, 4), ("act", 2, 4)]
    assert table["differences"][0]["arms"] == "rpt - act" and len(table["differences"][0]["ci95"]) == 2
    assert json.loads((work / "act_2_seed1" / "eval" / "results.json").read_text())["method"] == "act"
    # --diffusion-config reaches the diffusion arm's fine-tuning alone
    planned = _experiment("sample_complexity.py", tiny_run, tmp_path, "--demos", "2", "--arms", "act", "diffusion",
                          "--epochs", "4", "--diffusion-config", "sampler=ddim", "inference_steps=5",
                          "--dry-run")["stdout"]
    finetunes = {line.split("] ")[1].split(":")[0]: line for line in planned.splitlines()
                 if "rpt-torchrl finetune" in line}
    assert "--config sampler=ddim inference_steps=5" in finetunes["diffusion_16x_2"]  # its default budget: 16x
    assert "--epochs 64 " in finetunes["diffusion_16x_2"]  # 16 x the 4 epochs
    assert "--config" not in finetunes.get("act_2", "")  # act_2 is finished: not planned at all
    # --diffusion-budget: a separate arm with K times the epochs
    planned = _experiment("sample_complexity.py", tiny_run, tmp_path, "--demos", "2", "--arms", "diffusion",
                          "--diffusion-budget", "3", "--dry-run")["stdout"]
    [longer] = [line for line in planned.splitlines() if "rpt-torchrl finetune" in line]
    assert longer.split("] ")[1].startswith("diffusion_3x_2:") and "--epochs 6 " in longer  # 3 x the 2 epochs
    refused = subprocess.run([sys.executable, str(EXPERIMENTS / "sample_complexity.py"), "--diffusion-budget", "0"],
                             capture_output=True, text=True)
    assert refused.returncode == 2 and "--diffusion-budget: must be a whole number" in refused.stderr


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


# --- the pipeline's bookkeeping and its report, without running the method ---

import dataclasses  # noqa: E402

from rpt_torchrl import pipeline  # noqa: E402
from rpt_torchrl.identity import SettingsMismatchError  # noqa: E402


class _FakeStages:
    """Stand-ins for the stage functions: each writes what the next stage and the report read."""

    def __init__(self, monkeypatch):
        import rpt_torchrl.data
        import rpt_torchrl.evaluate
        import rpt_torchrl.train
        import rpt_torchrl.train.finetune
        import rpt_torchrl.train.importance
        import rpt_torchrl.vision

        self.calls: list[str] = []
        self.fail: str | None = None
        monkeypatch.setattr(rpt_torchrl.data, "collect", self._record("collect", self._mkdir))
        monkeypatch.setattr(rpt_torchrl.vision, "pretrain_mae", self._record("vision", self._vision))
        monkeypatch.setattr(rpt_torchrl.vision, "encode_dataset", self._record("encode", self._mkdir))
        monkeypatch.setattr(rpt_torchrl.train, "pretrain", self._record("pretrain", self._training))
        monkeypatch.setattr(rpt_torchrl.train.finetune, "finetune", self._record("finetune", self._training))
        monkeypatch.setattr(rpt_torchrl.evaluate, "evaluate", self._record("evaluate", self._evaluate))
        monkeypatch.setattr(rpt_torchrl.train.importance, "run_importance",
                            lambda run: {"loss": {"intact": 0.1, "state": 0.2}})
        monkeypatch.setattr(pipeline, "machine_description", lambda: "a test machine, 2 CPU cores")

    def _record(self, name, make):
        def stage(*args, **kwargs):
            self.calls.append(name)
            if name == self.fail:
                raise KeyboardInterrupt  # the run is stopped here
            return make(*args, **kwargs)
        return stage

    @staticmethod
    def _mkdir(_, out, *args, **kwargs):
        pathlib.Path(out).mkdir(parents=True, exist_ok=True)

    @staticmethod
    def _vision(_, spec, *args, **kwargs):
        pathlib.Path(spec).parent.mkdir(parents=True, exist_ok=True)
        pathlib.Path(spec).write_bytes(b"encoder")

    @staticmethod
    def _training(_, out, **kwargs):
        pathlib.Path(out).mkdir(parents=True, exist_ok=True)
        (pathlib.Path(out) / "summary.json").write_text(json.dumps({"finished": True, "validation": {
            "masked_loss": 0.5, "mean_baseline": 1.0, "bc_loss": 0.1}}))

    @staticmethod
    def _evaluate(run, *, out, episodes, seed, **kwargs):
        pathlib.Path(out).mkdir(parents=True, exist_ok=True)
        result = {"success_rate": 0.5, "ci95": [0.2, 0.8], "successes": episodes // 2, "episodes": episodes,
                  "seeds": [seed, seed + episodes - 1]}
        (pathlib.Path(out) / "results.json").write_text(json.dumps(result))
        return result


def test_a_stage_is_done_iff_its_record_holds_the_same_settings(tmp_path, monkeypatch):
    fake = _FakeStages(monkeypatch)
    out = tmp_path / "pipe"
    first = pipeline.run_pipeline(out, progress=False, parallel_arms=1)
    everything = ["collect", "collect", "vision", "encode", "encode", "pretrain", "finetune", "evaluate",
                  "finetune", "evaluate"]  # one arm's chain after the other
    assert fake.calls == everything
    assert not any(t["skipped"] for t in first["timings"].values())
    record = json.loads((out / "vision" / "stage.json").read_text())
    assert record["stage"] == "vision (MAE)" and record["settings"]["mae.seed"] == 0
    # a finished pipeline: the rerun redoes nothing and reports the same
    fake.calls.clear()
    again = pipeline.run_pipeline(out, progress=False, parallel_arms=1)
    assert fake.calls == []
    assert all(t["skipped"] for t in again["timings"].values())
    assert again["success_rate"] == first["success_rate"]
    assert [t["seconds"] for t in again["timings"].values()] == [t["seconds"] for t in first["timings"].values()]
    # other settings in the same directory are refused, naming the field
    with pytest.raises(SettingsMismatchError, match=r"vision \(MAE\)'\) was made with other settings "
                                                    r"\(mae\.seed: recorded 0, asked 1\)"):
        pipeline.run_pipeline(out, seed=1, progress=False, parallel_arms=1)
    assert fake.calls == []


def test_a_stopped_pipeline_resumes_at_the_stage_it_stopped_in(tmp_path, monkeypatch):
    fake = _FakeStages(monkeypatch)
    fake.fail = "finetune"
    with pytest.raises(KeyboardInterrupt):
        pipeline.run_pipeline(tmp_path, progress=False, parallel_arms=1)
    assert not (tmp_path / "finetune_rpt" / "stage.json").exists()
    fake.calls.clear()
    fake.fail = None
    report = pipeline.run_pipeline(tmp_path, progress=False, parallel_arms=1)
    assert fake.calls == ["finetune", "evaluate", "finetune", "evaluate"]
    assert [n for n, t in report["timings"].items() if not t["skipped"]] == [
        "finetune rpt", "evaluate rpt", "finetune scratch", "evaluate scratch"]


def test_a_run_from_before_stage_records_resumes_without_training_its_encoder_again(tmp_path, monkeypatch):
    fake = _FakeStages(monkeypatch)
    pipeline.run_pipeline(tmp_path, progress=False, parallel_arms=1)
    vision = json.loads((tmp_path / "vision" / "stage.json").read_text())["settings"]
    for record in tmp_path.glob("**/stage.json"):
        record.unlink()
    # the old vision guard: the settings themselves, the MAE fields nested
    mae = {k.removeprefix("mae."): v for k, v in vision.items() if k.startswith("mae.")}
    (tmp_path / "vision" / "stage.json").write_text(json.dumps({"mae": mae, "data": vision["data"]}))
    fake.calls.clear()
    pipeline.run_pipeline(tmp_path, progress=False, parallel_arms=1)
    assert "vision" not in fake.calls and fake.calls.count("finetune") == 2


def _report(**changes):
    report = {
        "preset": "tiny", "task": "pick", "demos": 5, "pretrain_tasks": ["pick", "bin_pick"],
        "pretrain_episodes": {"pick": 120, "bin_pick": 120}, "encoder": "runs/p/vision/encoder.pt", "chunk_size": 8,
        "success_rate": {"rpt": {"rate": 0.5, "ci95": [0.2, 0.8], "successes": 3, "episodes": 6},
                         "scratch": {"rate": 0.0, "ci95": [2.8e-17, 0.39], "successes": 0, "episodes": 6}},
        "eval_seeds": [1_000_000, 1_000_005], "train_seed": 0,
        "pretrain": {"validation": {"masked_loss": 0.5, "mean_baseline": 1.0}}, "finetune": {},
        "input_importance": {}, "timings": {"collect pick": {"seconds": 3.0, "skipped": False}},
        "total_seconds": 3.0, "preset_settings": dataclasses.asdict(pipeline.PRESETS["tiny"]),
        "machine": "a test machine", "command": "rpt-torchrl pipeline --preset tiny --task pick --out runs/p",
    }
    return report | changes


def test_the_report_names_the_actual_chunk_size_and_the_episodes_plainly():
    text = pipeline._markdown(_report())
    assert "each 8-action chunk open loop" in text and "16-action" not in text
    assert "- pre-training data: pick 120, bin_pick 120 episodes" in text
    assert "{" not in text
    assert "fine-tuning steps" not in text  # a report from before step budgets: no budget line


def test_the_report_says_whose_step_budget_a_peer_trained():
    searched = pipeline._markdown(_report(step_budgets={"diffusion": 16}))
    assert "- diffusion: 16× the other arms' fine-tuning steps, the budget its search chose" in searched
    chosen = pipeline._markdown(_report(step_budgets={"diffusion": 4}))
    assert "- diffusion: 4× the other arms' fine-tuning steps, set by --diffusion-budget (its search chose 16×)" in chosen


def test_a_zero_success_rate_is_drawn_and_labelled():
    ax = pipeline.success_figure(_report()).axes[0]
    assert [t.get_text() for t in ax.texts] == ["50%", "0%"]
    (markers,) = [line for line in ax.lines if line.get_marker() == "D"]  # not the error bars' caps
    assert list(markers.get_ydata()) == [0.5, 0.0] and not markers.get_clip_on()


def test_curve_titles_are_short_and_fit_the_image():
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    from rpt_torchrl.viz.curves import curves_figure

    long_path = "/work/" + "a-very-long-directory-name/" * 4 + "pretrain"
    fig = curves_figure({"train": ([0, 1], [1.0, 0.5])},
                        title=f"fine-tuning ({long_path}, trainable=all, with a few more words to wrap)")
    title = fig.axes[0].title
    assert "/work" not in title.get_text() and "(pretrain, trainable=all" in title.get_text()
    renderer = FigureCanvasAgg(fig).get_renderer()
    box = title.get_window_extent(renderer)
    assert box.x0 >= 0 and box.x1 <= fig.bbox.width and box.y1 <= fig.bbox.height


def test_report_and_plot_files_get_the_usual_mode(tmp_path):
    import numpy as np

    from rpt_torchrl.viz import plot_curves, save_gif, save_png

    old = os.umask(0o022)
    try:
        pipeline.write_report(_report(), tmp_path)
        plot_curves({"train": ([0, 1], [1.0, 0.5])}, tmp_path / "curves.png")
        save_png(np.zeros((4, 4, 3), np.uint8), tmp_path / "sheet.png")
        save_gif(np.zeros((2, 4, 4, 3), np.uint8), tmp_path / "episode.gif")
    finally:
        os.umask(old)
    modes = {p.name: p.stat().st_mode & 0o777 for p in tmp_path.iterdir()}
    assert modes == dict.fromkeys(["report.json", "report.md", "success.png", "curves.png", "sheet.png",
                                   "episode.gif"], 0o644)


def test_every_task_has_collection_seeds():
    from rpt_torchrl.envs import env_tasks

    assert set(pipeline.TASK_SEEDS) == set(env_tasks())
    seeds = sorted(pipeline.TASK_SEEDS.values())
    assert all(b - a >= 100_000 for a, b in zip(seeds, seeds[1:])) and seeds[-1] < 1_000_000  # disjoint, unseen in eval


@pytest.mark.slow
def test_diffusion_sampler_study_on_the_tiny_run(tiny_run, tmp_path):
    """Every sampler scored on the tiny run's diffusion arm, from the prior mean and sampled."""
    script = str(EXPERIMENTS / "diffusion_sampler.py")
    done = subprocess.run([sys.executable, script, "--run", str(tiny_run / "finetune_diffusion"), "--data",
                           str(tiny_run / "encoded" / "pick"), "--results", str(tmp_path), "--timing-repeats", "1",
                           "--max-windows", "64"],
                          capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-3000:]
    table = json.loads((tmp_path / "table.json").read_text())
    sys.path.insert(0, str(EXPERIMENTS))
    from diffusion_sampler import SAMPLERS

    # the tiny run's diffusion arm has the default squared-cosine schedule, which TorchRL's DDPM step refuses
    assert [r["sampler"] for r in table["rows"]] == [name for name, f in SAMPLERS if f["sampler"] != "ddpm"]
    assert "skipped: schedule='squaredcos' with sampler='ddpm'" in done.stdout
    for row in table["rows"]:
        assert all(math.isfinite(row[k]) and row[k] >= 0 for k in
                   ("val_bc_loss_zero_start", "val_bc_loss_sampled", "val_bc_loss_mean_of_8", "ms_per_chunk"))
    clipped = next(r for r in table["rows"] if r["fields"].get("clip_sample") == 2.0)
    assert clipped["val_bc_loss_sampled"] != clipped["val_bc_loss_zero_start"]  # the two modes differ
    wrong = subprocess.run([sys.executable, script, "--run", str(tiny_run / "finetune_rpt"), "--data",
                            str(tiny_run / "encoded" / "pick"), "--results", str(tmp_path / "x")],
                           capture_output=True, text=True)
    assert wrong.returncode != 0 and "pass a diffusion run" in wrong.stderr


@pytest.mark.slow
def test_rl_finetune_experiment_on_the_tiny_run(tiny_run, tmp_path):
    rl_args = "--frames-per-batch 20 --minibatch-size 10 --max-steps 10 --hidden 16"
    ran = _experiment("rl_finetune.py", tiny_run, tmp_path, "--demos", "2", "--steps", "40", "--workers", "1",
                      "--rl-args", rl_args)
    table = json.loads((ran["results"] / "pick" / "table.json").read_text())
    assert [(r["arm"], r["stage"], r["episodes"]) for r in table["rows"]] == [
        ("rpt", "before", 2), ("rpt", "after", 2), ("scratch", "before", 2), ("scratch", "after", 2)]
    assert [d["arms"] for d in table["differences"]] == ["rpt: after RL - before", "scratch: after RL - before",
                                                         "after RL: rpt - scratch", "before RL: rpt - scratch"]
    assert [(c["arm"], c["iterations"], c["env_steps"]) for c in table["costs"]] == [("rpt", 2, 40), ("scratch", 2, 40)]
    work = ran["work"] / "pick"
    after = json.loads((work / "rpt" / "after" / "results.json").read_text())
    assert after["method"] == "rpt+residual_ppo" and after["seeds"] == [1_000_000, 1_000_001]
    points = ran["results"] / "pick" / "points" / "scratch"
    assert {p.name for p in points.iterdir()} >= {"before.json", "after.json", "progress.json", "rl_summary.json"}
    again = _experiment("rl_finetune.py", tiny_run, tmp_path, "--demos", "2", "--steps", "40", "--workers", "1",
                        "--rl-args", rl_args)
    assert not [line for line in again["stdout"].splitlines() if line.startswith("[") and "rpt-torchrl" in line]
    assert all(h["correction"] >= 0 for h in json.loads((points / "progress.json").read_text()))
    # a variant on a fresh work directory: the BC actor linked from --bc-from, its committed
    # before-evaluation restored; only RL and the after-evaluation run
    bc_from = tmp_path / "grid"
    (bc_from / "rpt_2").mkdir(parents=True)
    (bc_from / "rpt_2" / "finetune").symlink_to(work / "rpt" / "finetune", target_is_directory=True)
    variant = tmp_path / "variant"
    kept = variant / "results" / "pick" / "points" / "rpt"
    kept.mkdir(parents=True)
    for name in ("before.json", "bc_summary.json"):
        (kept / name).write_text((ran["results"] / "pick" / "points" / "rpt" / name).read_text())
    ran = _experiment("rl_finetune.py", tiny_run, variant, "--demos", "2", "--steps", "40", "--workers", "1",
                      "--arms", "rpt", "--bc-from", str(bc_from), "--rl-args", rl_args + " --lr 1e-3")
    commands = [line for line in ran["stdout"].splitlines() if line.startswith("[") and "rpt-torchrl" in line]
    assert [line.split("rpt-torchrl ")[1].split()[0] for line in commands] == ["rl-finetune", "evaluate"]
    assert (variant / "work" / "pick" / "rpt" / "finetune").is_symlink()


@pytest.mark.slow
def test_self_imitation_experiment_on_the_tiny_run(tiny_run, tmp_path):
    # the tiny run's actors never succeed: --rollout-failures keeps their episodes, so the wiring runs;
    # two rounds: the second collects with the first round's actor and clones on both rounds' rollouts
    ran = _experiment("rl_finetune.py", tiny_run, tmp_path, "--demos", "2", "--workers", "1", "--arms", "rpt",
                      "--algorithm", "self-imitation", "--rollouts", "2", "--rollout-failures", "--rounds", "2")
    lines = [line for line in ran["stdout"].splitlines() if line.startswith("[") and "rpt-torchrl" in line]
    commands = [line.split("rpt-torchrl ")[1].split()[0] for line in lines]
    assert commands == ["finetune", "evaluate", *["collect", "encode", "finetune", "evaluate"] * 2]
    work = ran["work"] / "pick" / "rpt"
    from rpt_torchrl.agents.rl_finetune import RL_SEED

    collects = [line for line in lines if " collect " in line]
    assert f"--policy {work / 'finetune'} " in collects[0] and f"--seed {RL_SEED} " in collects[0]
    assert f"--policy {work / 'imitation' / 'finetune'} " in collects[1] and f"--seed {RL_SEED + 10_000} " in collects[1]
    table = json.loads((ran["results"] / "pick" / "table.json").read_text())
    assert [(r["arm"], r["stage"], r["episodes"]) for r in table["rows"]] == [
        ("rpt", "before", 2), ("rpt", "after", 2), ("rpt", "after_2", 2)]
    assert [d["arms"] for d in table["differences"]] == ["rpt: after self-imitation - before",
                                                         "rpt: after_2 self-imitation - before"]
    assert [c["round"] for c in table["costs"]] == [1, 2]
    for cost in table["costs"]:
        assert cost["kept"] == 2 and cost["attempts"] >= 2 and cost["env_steps"] > 0 and cost["wall_s"] > 0
    from rpt_torchrl.train.checkpoint import load_checkpoint

    first, second = load_checkpoint(work / "imitation" / "finetune"), load_checkpoint(work / "imitation_2" / "finetune")
    assert len(first["demos"]["train"]) == 4  # both rollouts, then the same two demonstrations
    assert [pathlib.Path(p).name for p in first["data"]["paths"]] == ["rollouts_encoded", "pick"]
    assert len(second["demos"]["train"]) == 6
    assert [pathlib.Path(p).name for p in second["data"]["paths"]] == ["rollouts_encoded", "rollouts_2_encoded", "pick"]
    assert {p.name for p in (ran["results"] / "pick" / "points" / "rpt").iterdir()} == {
        "before.json", "after.json", "bc_summary.json", "rollouts.json", "imitation_summary.json",
        "after_2.json", "rollouts_2.json", "imitation_2_summary.json"}


POOL_SCRIPT = """
import concurrent.futures, multiprocessing, os, time
from rpt_torchrl.pipeline import exit_with_parent
if __name__ == "__main__":
    with concurrent.futures.ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn"),
                                                initializer=exit_with_parent, initargs=(os.getpid(),)) as pool:
        print(pool.submit(os.getpid).result(), flush=True)
        pool.submit(time.sleep, 120).result()
"""


def _running(pid: int) -> bool:
    """Whether ``pid`` is a live process (a zombie waiting to be reaped counts as ended)."""
    try:
        return pathlib.Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (FileNotFoundError, ProcessLookupError):
        return False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_an_arm_process_stops_when_the_pipeline_is_killed(tmp_path):
    # a pipeline stopped by `kill` must not leave its side-by-side arms training into --out
    script = tmp_path / "pool.py"
    script.write_text(POOL_SCRIPT)
    parent = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    try:
        worker = int(parent.stdout.readline())
        assert _running(worker)
        parent.kill()
        parent.wait(timeout=30)
        deadline = time.monotonic() + 20
        while _running(worker) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not _running(worker), "the pool's worker outlived its parent"
    finally:
        parent.kill()
