"""The experiment runner's bookkeeping (experiments/grid.py); the scripts themselves run in
tests/test_pipeline.py on the tiny pipeline's output."""

import json
import pathlib
import re
import sys

import pytest

sys.path.insert(0, str(pathlib.Path(__file__).parents[1] / "experiments"))

import grid  # noqa: E402


def test_scaled_epochs_give_equal_steps():
    assert grid.scaled_epochs(16, 100, 100) == 16
    assert grid.scaled_epochs(16, 25, 100) == 64
    assert grid.scaled_epochs(16, 30, 100) == 54  # rounded up, never fewer steps


def test_a_step_is_finished_only_when_its_output_says_so(tmp_path):
    summary = tmp_path / "summary.json"
    step = grid.Step(["true"], summary)
    assert not step.finished()
    summary.write_text(json.dumps({"finished": False}))
    assert not step.finished()  # a stopped run resumes
    summary.write_text(json.dumps({"finished": True}))
    assert step.finished()
    meta = tmp_path / "meta.json"
    meta.write_text(json.dumps({"num_episodes": 5}))
    assert not grid.Step(["true"], meta, min_episodes=10).finished()  # the dataset must grow
    assert grid.Step(["true"], meta, min_episodes=5).finished()
    results = tmp_path / "results.json"
    results.write_text(json.dumps({"episodes": 50}))
    assert not grid.Step(["true"], results, min_episodes=150).finished()  # evaluated again, on more layouts
    assert grid.Step(["true"], results, min_episodes=50).finished()


def test_a_resumed_step_is_recorded_as_the_command_that_makes_it(tmp_path):
    run = tmp_path / "rpt_25"
    fresh = grid.finetune_steps(data=["d"], init="scratch", run=run, task="pick", episodes=25, epochs=4,
                                eval_episodes=0)[0]
    (run / "finetune").mkdir(parents=True)
    (run / "finetune" / "checkpoint.pt").write_bytes(b"")  # an interrupted run on disk
    resumed = grid.finetune_steps(data=["d"], init="scratch", run=run, task="pick", episodes=25, epochs=4,
                                  eval_episodes=0)[0]
    assert resumed.command == fresh.command + " --resume"  # what runs
    assert resumed.recorded_command == fresh.recorded_command == fresh.command  # what a table records


def test_jobs_run_in_order_and_failures_are_named(tmp_path):
    marker = tmp_path / "a.txt"
    ok = grid.Job("ok", [grid.Step(["bash", "-c", f"echo one > {marker}"], marker),
                         grid.Step(["bash", "-c", f"echo two >> {marker}"], tmp_path / "never")])
    bad = grid.Job("bad", [grid.Step(["bash", "-c", "exit 3"], tmp_path / "nothing")])
    with pytest.raises(RuntimeError, match="bad: `bash -c 'exit 3'` exited 3"):
        grid.run_jobs([ok, bad], parallel=2, log_dir=tmp_path / "logs")
    assert marker.read_text() == "one\ntwo\n"
    # finished steps are skipped on a rerun (the first step's output exists)
    grid.run_jobs([grid.Job("again", ok.steps[:1])], parallel=1, log_dir=tmp_path / "logs")
    assert marker.read_text() == "one\ntwo\n"


def test_cli_steps_fork_from_a_server_that_imported_the_cli(tmp_path):
    # the step's own output and exit code, as a subprocess would give them; a one-line error for bad input
    helped = grid.Job("help", [grid.Step(["rpt-torchrl", "finetune", "--help"], tmp_path / "never")])
    grid.run_jobs([helped], parallel=1, log_dir=tmp_path / "logs")
    assert "usage: rpt-torchrl finetune" in (tmp_path / "logs" / "help.log").read_text()
    missing = tmp_path / "no_such_dataset"
    bad = grid.Job("bad", [grid.Step(["rpt-torchrl", "finetune", "--data", str(missing), "--init", "scratch", "--out",
                                      str(tmp_path / "out")], tmp_path / "never")])
    with pytest.raises(RuntimeError, match="bad: `rpt-torchrl finetune .*` exited 2"):
        grid.run_jobs([bad], parallel=1, log_dir=tmp_path / "logs")
    log = (tmp_path / "logs" / "bad.log").read_text()
    assert f"$ rpt-torchrl finetune --data {missing} --init scratch" in log and str(missing) in log.splitlines()[-1]


def test_parallel_jobs_print_whole_lines(tmp_path, capsys):
    # the experiment tests read the planned commands back from these lines, one job per line; a tiny
    # switch interval makes the threads change places as often as a loaded machine does
    interval = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)
    jobs = [grid.Job(f"job{i}", [grid.Step(["echo", f"step{k}", "x" * 200], tmp_path / "never") for k in range(3)])
            for i in range(200)]
    try:
        grid.run_jobs(jobs, parallel=8, log_dir=tmp_path / "logs", dry_run=True)
    finally:
        sys.setswitchinterval(interval)
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 200 * 4
    pattern = re.compile(r"\[\d\d:\d\d:\d\d\] job\d+: (echo step\d x{200}|done)")
    assert [line for line in lines if not pattern.fullmatch(line)] == []


def test_results_list_unmeasured_points(tmp_path):
    run = tmp_path / "point"
    (run / "eval").mkdir(parents=True)
    (run / "finetune").mkdir()
    (run / "eval" / "results.json").write_text(json.dumps(
        {"successes": 5, "episodes": 50, "success_rate": 0.1, "ci95": [0.04, 0.21], "seeds": [1_000_000, 1_000_049],
         "elapsed_s": 1.0, "train_demos": 25}))
    (run / "finetune" / "summary.json").write_text(json.dumps(
        {"validation": {"bc_loss": 0.05}, "step": 100, "elapsed_s": 2.0, "finished": True}))
    done, pending = grid.Job("rpt_25", []), grid.Job("scratch_25", [])
    points = [(done, grid.point(run, init="rpt", demos=25)), (pending, grid.point(tmp_path / "missing", init="s"))]
    rows = grid.write_results(tmp_path / "out", title="t", points=points, columns=["init", "demos"], argv=["x.py"])
    assert [r["init"] for r in rows] == ["rpt"]
    table = (tmp_path / "out" / "table.md").read_text()
    assert "| rpt | 25 | 5/50 | 10.0% | 4.0%–21.0% | 0.0500 | 100 |" in table
    assert "Not measured yet (rerun the command to run them): scratch_25." in table
    assert json.loads((tmp_path / "out" / "table.json").read_text())["not_measured"] == ["scratch_25"]
    grid.plot_rates(tmp_path / "out" / "p.png", {"rpt": ([25], rows)}, xlabel="demos", title="t")
    assert (tmp_path / "out" / "p.png").stat().st_size > 0


def test_finetune_steps_pass_the_policy_settings(tmp_path):
    fine, evaluate = grid.finetune_steps(data=["d"], init="scratch", run=tmp_path / "r", task="pick", episodes=5,
                                         epochs=3, eval_episodes=50, temporal_ensemble=0.01,
                                         mask_past=("action", "state"))
    assert fine.argv[fine.argv.index("--mask-past") + 1:][:2] == ["action", "state"]
    assert evaluate.argv[evaluate.argv.index("--temporal-ensemble") + 1] == "0.01"
    plain, _ = grid.finetune_steps(data=["d"], init="scratch", run=tmp_path / "r", task="pick", episodes=5,
                                   epochs=3, eval_episodes=50)
    assert "--mask-past" not in plain.argv


def test_more_evaluation_episodes_evaluate_again_but_never_into_a_linked_pipeline_run(tmp_path):
    run = tmp_path / "r"
    (run / "eval").mkdir(parents=True)
    (run / "eval" / "results.json").write_text(json.dumps({"episodes": 50}))
    _, evaluate = grid.finetune_steps(data=["d"], init="scratch", run=run, task="pick", episodes=5, epochs=3,
                                      eval_episodes=150)
    assert not evaluate.finished()
    linked = tmp_path / "linked"
    linked.mkdir()
    (linked / "eval").symlink_to(run / "eval", target_is_directory=True)
    _, evaluate = grid.finetune_steps(data=["d"], init="scratch", run=linked, task="pick", episodes=5, epochs=3,
                                      eval_episodes=150)
    assert evaluate.finished()  # the pipeline's own 50 episodes stand


def test_a_pipeline_point_is_reused_only_with_the_same_settings(tmp_path):
    base = tmp_path / "base"
    for name in ("finetune_rpt", "eval_rpt"):
        (base / name).mkdir(parents=True)
    (base / "eval_rpt" / "results.json").write_text("{}")
    settings = {"demos": 10, "finetune_epochs": 4, "eval_episodes": 50, "temporal_ensemble": 0.01,
                "mask_past": ["action"]}
    (base / "report.json").write_text(json.dumps({"task": "pick", "preset_settings": settings}))
    paths = {"base": base}
    same = dict(init="rpt", task="pick", demos=10, epochs=4, eval_episodes=50, temporal_ensemble=0.01)
    assert not grid.reuse_pipeline_run(tmp_path / "a", paths, **same)  # the base masked past actions
    assert not grid.reuse_pipeline_run(tmp_path / "c", paths, **same, mask_past=("action",), seed=1)  # other seed
    assert not grid.reuse_pipeline_run(tmp_path / "d", paths, **{**same, "init": "act"}, mask_past=("action",))
    # The pipeline trains every arm at its defaults, without a moving average.
    assert not grid.reuse_pipeline_run(tmp_path / "e", paths, **same, mask_past=("action",), ema=0.9999)
    assert not grid.reuse_pipeline_run(tmp_path / "f", paths, **same, mask_past=("action",),
                                       peer_config=("sampler=ddim",))
    assert grid.reuse_pipeline_run(tmp_path / "b", paths, **same, mask_past=("action",))
    assert (tmp_path / "b" / "finetune").resolve() == (base / "finetune_rpt").resolve()
    # the pipeline's diffusion arm trained its step budget: 16x the preset's epochs is its point, 1x is not
    for name in ("finetune_diffusion", "eval_diffusion"):
        (base / name).mkdir()
    (base / "eval_diffusion" / "results.json").write_text("{}")
    (base / "report.json").write_text(json.dumps({"task": "pick", "preset_settings": settings,
                                                  "step_budgets": {"diffusion": 16}}))
    diffusion = {**same, "init": "diffusion", "mask_past": ("action",)}
    assert not grid.reuse_pipeline_run(tmp_path / "g", paths, **diffusion)
    assert grid.reuse_pipeline_run(tmp_path / "h", paths, **{**diffusion, "epochs": 64})


def _finished_point(run, *, init="scratch", demos=50, epochs=32, episodes=50, mask_past=(), data=("enc/stack",)):
    import torch

    from rpt_torchrl.train.checkpoint import CHECKPOINT_FORMAT, CHECKPOINT_VERSION

    (run / "finetune").mkdir(parents=True)
    (run / "eval").mkdir()
    torch.save({"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, "kind": "finetune",
                "mask_past": list(mask_past), "data": {"paths": [str(p) for p in data]}},
               run / "finetune" / "checkpoint.pt")
    (run / "finetune" / "summary.json").write_text(json.dumps({"finished": True, "epochs": epochs}))
    (run / "eval" / "results.json").write_text(json.dumps(
        {"init": str(init), "task": "stack", "train_demos": demos, "trainable": "all", "seed": grid.EVAL_SEED,
         "episodes": episodes, "temporal_ensemble": 0.01}))


def test_another_experiments_point_is_reused_only_when_it_is_the_same_run(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    source = tmp_path / "sample_complexity" / "scratch_50"
    _finished_point(source)
    same = dict(data=["enc/stack"], init="scratch", task="stack", demos=50, epochs=32, eval_episodes=50,
                temporal_ensemble=0.01)
    for name, change in [("epochs", {"epochs": 16}), ("demos", {"demos": 25}), ("init", {"init": "pre"}),
                         ("data", {"data": ["enc/pick"]}), ("task", {"task": "pick"}),
                         ("episodes", {"eval_episodes": 150}), ("execution", {"temporal_ensemble": None}),
                         ("mask", {"mask_past": ("action",)}), ("trainable", {"trainable": "head"})]:
        assert not grid.reuse_point(tmp_path / name, source, **{**same, **change}), name
        assert not (tmp_path / name).exists()
    assert grid.reuse_point(tmp_path / "linked", source, **same)
    assert (tmp_path / "linked" / "eval").resolve() == (source / "eval").resolve()
    # linked: finished as it stands, never evaluated again into the other experiment's point
    fine, evaluate = grid.finetune_steps(data=["enc/stack"], init="scratch", run=tmp_path / "linked", task="stack",
                                         episodes=50, epochs=32, eval_episodes=50)
    assert fine.finished() and evaluate.finished()
    assert not grid.reuse_point(tmp_path / "linked", source, **same)  # an existing run is never replaced


def test_a_missing_base_run_is_an_error_the_script_turns_into_its_exit_code(tmp_path, capsys, monkeypatch):
    with pytest.raises(ValueError, match=r"--base .*missing has no finished pipeline run: run `rpt-torchrl pipeline"):
        grid.base_paths(tmp_path / "missing")
    monkeypatch.setattr(sys, "argv", ["sample_complexity.py", "--base", str(tmp_path / "missing")])
    assert grid.run_script(lambda: grid.base_paths(tmp_path / "missing")) == 1
    err = capsys.readouterr().err
    assert err.startswith("sample_complexity.py: error: --base ") and err.count("\n") == 1


def test_an_experiment_script_without_its_base_run_exits_with_one_line(tmp_path):
    import subprocess

    script = pathlib.Path(__file__).parents[1] / "experiments" / "sample_complexity.py"
    done = subprocess.run([sys.executable, str(script), "--base", str(tmp_path / "missing")], capture_output=True,
                          text=True, timeout=600)
    assert done.returncode == 1
    assert "Traceback" not in done.stderr and "has no finished pipeline run" in done.stderr


def test_the_task_option_takes_its_choices_from_the_task_registry(monkeypatch):
    from rpt_torchrl.envs import TASKS

    monkeypatch.setitem(TASKS, "wipe", object)
    assert grid.experiment_parser(None, name="x").parse_args(["--task", "wipe"]).task == "wipe"


def test_tables_and_plots_get_the_usual_mode(tmp_path):
    import os

    old = os.umask(0o022)
    try:
        grid.write_results(tmp_path, title="t", points=[], columns=["init"], argv=["x.py"])
        row = {"success_rate": 0.0, "ci95": [2.8e-17, 0.3]}  # a Wilson bound a rounding error above 0%
        grid.plot_rates(tmp_path / "success.png", {"rpt": ([1], [row])}, xlabel="demos", title="t")
    finally:
        os.umask(old)
    assert {p.name: p.stat().st_mode & 0o777 for p in tmp_path.iterdir()} == dict.fromkeys(
        ["table.md", "table.json", "success.png"], 0o644)


import compare  # noqa: E402


def _evaluation(path: pathlib.Path, flags, seed=1_000_000, encoder=None):
    path.parent.mkdir(parents=True, exist_ok=True)
    records = [{"episode": e, "success": bool(f)} for e, f in enumerate(flags)]
    path.write_text(json.dumps({"seed": seed, "per_episode": records[::-1],  # order on disk does not matter
                                **({"encoder": {"sha256": encoder}} if encoder else {})}))
    return path


def test_outcomes_pair_the_seeds_on_their_common_layouts(tmp_path):
    a = _evaluation(tmp_path / "a.json", [1, 0, 1, 1])
    b = _evaluation(tmp_path / "b.json", [0, 0, 1])
    assert compare.outcomes([a, b]).tolist() == [[True, False, True], [False, False, True]]
    assert compare.outcomes([a, tmp_path / "missing.json"]) is None
    other = _evaluation(tmp_path / "c.json", [1, 1, 1], seed=2_000_000)
    with pytest.raises(ValueError, match="different seeds"):
        compare.outcomes([a, other])


def test_episodes_are_placed_by_their_layout_and_a_gap_is_refused(tmp_path):
    path = tmp_path / "gap.json"
    records = [{"episode": e, "seed": 1_000_000 + e, "success": f} for e, f in [(0, True), (2, True), (3, False)]]
    path.write_text(json.dumps({"seed": 1_000_000, "per_episode": records}))
    with pytest.raises(ValueError, match=r"lacks layouts \[1000001\].*rerun the same"):
        compare.outcomes([path])
    # the layout each record names, not its position, sets its column
    path.write_text(json.dumps({"seed": 1_000_000, "per_episode": [
        {"episode": 1, "seed": 1_000_001, "success": False}, {"episode": 0, "seed": 1_000_000, "success": True}]}))
    assert compare.outcomes([path]).tolist() == [[True, False]]


def test_points_of_one_table_share_their_first_layout(tmp_path):
    runs = {}
    for name, seed in [("rpt", 1_000_000), ("scratch", 1_000_400)]:
        _evaluation(tmp_path / name / "eval" / "results.json", [1, 0, 1, 0], seed=seed)
        runs[name, 25] = [tmp_path / name]
    with pytest.raises(ValueError, match=r"different seeds \[1000000, 1000400\] \(expected 1000000\)"):
        compare.point_flags(runs)


def test_a_point_kept_from_a_longer_evaluation_is_compared_on_the_shared_layouts():
    import numpy as np

    longer = np.array([[1] * 70 + [0] * 70] * 3, dtype=bool)
    shorter = np.array([[1] * 70] * 3, dtype=bool)
    d = compare.difference(shorter, longer)
    assert d["shared_layouts"] == 70 and d["difference"] == 0 and not d["established"]


def test_a_comparison_pools_seeds_and_names_established_differences(tmp_path):
    import numpy as np

    good = np.array([[1] * 60 + [0] * 10] * 3, dtype=bool)  # 86% on every seed
    poor = np.array([[1] * 20 + [0] * 50] * 3, dtype=bool)  # 29%
    same = good.copy()
    one = compare.summarize(good[:1])
    assert one["interval"] == "Wilson" and one["episodes"] == 70
    pooled = compare.summarize(good)
    assert pooled["seeds"] == 3 and pooled["episodes"] == 210 and pooled["ci95"][0] < pooled["rate"] < pooled["ci95"][1]
    table = compare.write_comparison(
        tmp_path, title="t", x_name="demos", flags={("rpt", 25): good, ("scratch", 25): poor, ("act", 25): same},
        arms=["rpt", "scratch", "act", "diffusion"], xs=[25], reference="rpt", argv=["python", "x.py"],
        machine="test machine")
    diffs = {d["arms"]: d for d in table["differences"]}
    assert diffs["rpt - scratch"]["established"] and diffs["rpt - scratch"]["ci95"][0] > 0.4
    assert not diffs["rpt - act"]["established"] and diffs["rpt - act"]["difference"] == 0
    text = (tmp_path / "table.md").read_text()
    assert "| 25 | rpt - scratch | +57.1 |" in text and "**yes**" in text
    assert "Not measured yet (rerun the command to run them): diffusion at demos 25." in text
    compare.plot_comparison(tmp_path / "p.png", table["rows"], x_name="demos", arms=["rpt", "scratch"],
                            xlabel="demos", title="t")
    assert (tmp_path / "p.png").stat().st_size > 0


def test_a_comparison_says_which_seeds_read_another_base_runs_encoder(tmp_path):
    # points kept from an earlier base run (another session's encoder) are shown, never silently pooled as one base
    runs = {}
    for arm, digests in {"rpt": ["aaaa1111", "aaaa1111"], "scratch": ["bbbb2222", "aaaa1111"]}.items():
        for seed, digest in enumerate(digests):
            run = tmp_path / "work" / f"{arm}_25_seed{seed}"
            _evaluation(run / "eval" / "results.json", [1, 0, 1], encoder=digest + "0" * 56)
            runs.setdefault((arm, 25), []).append(run)
    runs["act", 25] = [tmp_path / "work" / "act_25"]  # not evaluated yet: no encoder, no row
    encoders = compare.point_encoders(runs)
    assert encoders == {("rpt", 25): ["aaaa1111"] * 2, ("scratch", 25): ["bbbb2222", "aaaa1111"]}
    table = compare.write_comparison(
        tmp_path / "t", title="t", x_name="demos", flags=compare.point_flags(runs), arms=["rpt", "scratch", "act"],
        xs=[25], reference="rpt", argv=["x.py"], machine="m", encoders=encoders)
    assert table["differences"][0]["shared_encoder"] == [False, True]
    text = (tmp_path / "t" / "table.md").read_text()
    assert "| 25 | scratch | 4/6 (2 seeds) | 66.7% |" in text and "| bbbb2222, aaaa1111 |" in text
    assert text.rstrip().count("| seeds 1 only |") == 1
    assert compare.encoder_digest(_evaluation(tmp_path / "old.json", [1])) == "?"  # from before encoders were kept


def test_a_pooled_comparison_names_every_machine_its_points_ran_on(tmp_path):
    runs = {}
    for seed, machine in enumerate(["cpu a, mujoco 4.0.1", None, "cpu a, mujoco 4.0.1", "cpu b, mujoco 4.0.1"]):
        run = tmp_path / "work" / f"rpt_25_seed{seed}"
        path = _evaluation(run / "eval" / "results.json", [1, 0, 1])
        if machine:  # seed 1 is an evaluation written before results.json recorded its machine
            path.write_text(json.dumps({**json.loads(path.read_text()), "machine": machine}))
        runs.setdefault(("rpt", 25), []).append(run)
    runs["scratch", 25] = [tmp_path / "work" / "scratch_25"]  # not evaluated yet: not counted
    machines = compare.point_machines(runs)
    assert machines == ["cpu a, mujoco 4.0.1", "not recorded", "cpu b, mujoco 4.0.1"]
    table = compare.write_comparison(tmp_path / "t", title="t", x_name="demos", flags=compare.point_flags(runs),
                                     arms=["rpt"], xs=[25], reference="rpt", argv=["x.py"], machine="the writer",
                                     measured_on=machines)
    assert table["measured_on"] == machines and table["machine"] == "the writer"
    text = (tmp_path / "t" / "table.md").read_text()
    assert ("Evaluations measured on (each point's `results.json`): cpu a, mujoco 4.0.1; not recorded; "
            "cpu b, mujoco 4.0.1.") in text


def test_finetune_steps_of_a_peer_arm(tmp_path):
    (fine,) = grid.finetune_steps(data=["d"], init="scratch", run=tmp_path / "r", task="pick", episodes=5, epochs=3,
                                  eval_episodes=0, method="act", seed=2, config=["kl_weight=1"], lr=1e-3)
    assert fine.argv[fine.argv.index("--method") + 1] == "act" and "--init" not in fine.argv
    assert fine.argv[fine.argv.index("--seed") + 1] == "2" and fine.argv[fine.argv.index("--lr") + 1] == "0.001"
    assert fine.argv[fine.argv.index("--config") + 1] == "kl_weight=1" and "--ema" not in fine.argv
    (averaged,) = grid.finetune_steps(data=["d"], init="scratch", run=tmp_path / "r", task="pick", episodes=5,
                                      epochs=3, eval_episodes=0, method="diffusion", ema=0.9999)
    assert averaged.argv[averaged.argv.index("--ema") + 1] == "0.9999"


def test_the_peer_search_trains_each_setting_at_its_budget_and_average(tmp_path, monkeypatch, capsys):
    import peer_search

    base = tmp_path / "base"
    (base / "pretrain").mkdir(parents=True)
    (base / "pretrain" / "summary.json").write_text("{}")
    (base / "encoded" / "pick").mkdir(parents=True)
    (base / "encoded" / "pick" / "meta.json").write_text("{}")
    monkeypatch.setattr(sys, "argv", ["peer_search.py", "--base", str(base), "--work", str(tmp_path / "w"),
                                      "--results", str(tmp_path / "r"), "--methods", "diffusion", "--epochs", "2",
                                      "--dry-run"])
    assert grid.run_script(peer_search.main) == 0
    commands = [line for line in capsys.readouterr().out.splitlines() if "rpt-torchrl finetune" in line]
    by_name = {line.split("]")[1].split(":")[0].strip(): line for line in commands}
    assert len(by_name) == len(peer_search.SEARCH["diffusion"])
    assert "--epochs 32" in by_name["diffusion_ddim_cosine_16x_ema"] and "--ema 0.9999" in by_name["diffusion_ddim_cosine_16x_ema"]
    assert "--epochs 2 " in by_name["diffusion_ddim_linear_1x"] and "--ema" not in by_name["diffusion_ddim_linear_1x"]
    assert all("sampler=ddim inference_steps=10" in line for line in commands)


def test_a_saved_point_is_restored_and_not_run_again(tmp_path):
    run, store = tmp_path / "work" / "rpt_25", tmp_path / "results" / "points"
    (run / "finetune").mkdir(parents=True)
    (run / "eval").mkdir()
    (run / "finetune" / "summary.json").write_text(json.dumps({"finished": True, "step": 7}))
    (run / "eval" / "results.json").write_text(json.dumps({"episodes": 70, "successes": 30}))
    grid.save_point(run, store)
    assert json.loads((store / "rpt_25" / "results.json").read_text())["successes"] == 30
    fresh = tmp_path / "other_machine" / "rpt_25"  # the work directory is gone
    assert grid.restore_point(fresh, store) and not grid.restore_point(fresh, store)
    steps = grid.finetune_steps(data=["d"], init="scratch", run=fresh, task="pick", episodes=25, epochs=3,
                                eval_episodes=70)
    assert all(step.finished() for step in steps)


def test_a_point_made_with_other_settings_is_refused_not_reused(tmp_path):
    """A saved point restored under a command that asks for other demos, epochs, task, arm or ensembling:
    one line naming the field, never a silently reused result (a point's name need not hold its settings)."""
    from rpt_torchrl.identity import SettingsMismatchError

    run, store = tmp_path / "work" / "rpt", tmp_path / "results" / "points"
    (run / "finetune").mkdir(parents=True)
    (run / "eval").mkdir()
    (run / "finetune" / "summary.json").write_text(json.dumps({"finished": True, "epochs": 16}))
    (run / "eval" / "results.json").write_text(json.dumps(
        {"episodes": 70, "task": "aloha_transfer_cube", "train_demos": 50, "method": "rpt", "temporal_ensemble": 0.01}))
    grid.save_point(run, store)
    fresh = tmp_path / "later" / "rpt"
    grid.restore_point(fresh, store)
    asked = dict(data=["d"], init="p", run=fresh, task="aloha_transfer_cube", episodes=50, epochs=16, eval_episodes=70,
                 temporal_ensemble=0.01)
    assert all(step.finished() for step in grid.finetune_steps(**asked))
    for field, value, recorded in [("episodes", 25, "train_demos: recorded 50, asked 25"),
                                   ("epochs", 32, "epochs: recorded 16, asked 32"),
                                   ("task", "aloha_insertion", "task: recorded 'aloha_transfer_cube'"),
                                   ("method", "act", "method: recorded 'rpt', asked 'act'"),
                                   ("temporal_ensemble", 0.1, "temporal_ensemble: recorded 0.01, asked 0.1")]:
        steps = grid.finetune_steps(**{**asked, field: value})
        with pytest.raises(SettingsMismatchError, match=re.escape(recorded)) as err:
            [step.finished() for step in steps]
        assert "move " in str(err.value) and "\n" not in str(err.value)
    # a record without a field (an older point) is not held to it
    (fresh / "eval" / "results.json").write_text(json.dumps({"episodes": 70}))
    assert grid.finetune_steps(**{**asked, "method": "act"})[1].finished()


def test_the_comparison_script_joins_consecutive_layouts_and_keys_rows_by_them(tmp_path, monkeypatch, capsys):
    def evaluation(name, flags, seed):
        return _evaluation(tmp_path / name / "results.json", flags, seed=seed).parent

    def run(*argv):
        monkeypatch.setattr(sys, "argv", ["compare.py", "--reference", "after", *argv])
        return grid.run_script(compare.main)

    before_first = evaluation("bf", [0] * 30 + [1] * 10, 1_000_000)
    before_fresh = evaluation("bn", [0] * 30 + [1] * 10, 1_000_040)
    after_first = evaluation("af", [1] * 40, 1_000_000)
    after_fresh = evaluation("an", [1] * 10 + [0] * 30 + [1] * 5, 1_000_040)  # 5 layouts more: left out
    out = tmp_path / "table"
    assert run("--results", str(out), "--arm", f"before={before_fresh}", "--arm", f"after={after_fresh}",
               "--arm", f"before={before_first}+{before_fresh}", "--arm", f"after={after_first / 'results.json'}+{after_fresh}") == 0  # a dir or its file
    table = json.loads((out / "table.json").read_text())
    rows = {(r["arm"], r["layouts"]): r["successes"] for r in table["rows"]}
    assert rows == {("before", "1000040..1000079"): 10, ("after", "1000040..1000079"): 10,
                    ("before", "1000000..1000079"): 20, ("after", "1000000..1000079"): 50}
    diffs = {d["layouts"]: d for d in table["differences"]}
    assert diffs["1000040..1000079"]["difference"] == 0 and not diffs["1000040..1000079"]["established"]
    assert diffs["1000000..1000079"]["established"] and diffs["1000000..1000079"]["arms"] == "after - before"
    capsys.readouterr()
    # layouts that do not follow on are refused in one line, naming the fix, and nothing is written
    assert run("--results", str(tmp_path / "t2"), "--arm", f"before={before_fresh}+{before_first}",
               "--arm", f"after={after_fresh}") == 1
    err = capsys.readouterr().err
    assert "join only consecutive layouts" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "t2").exists()


def test_rescoring_gives_a_diffusion_run_its_sampled_and_its_zero_start_held_out_loss(tmp_path, synthetic_encoded, monkeypatch):
    import rescore_held_out

    from rpt_torchrl.cli import main as cli
    from rpt_torchrl.data.encoded import load_encoded

    run = tmp_path / "diffusion"
    assert cli(["finetune", "--data", str(synthetic_encoded), "--method", "diffusion", "--episodes", "8", "--epochs", "2",
                "--batch-size", "8", "--out", str(run), "--quiet", "--config", "hidden_dim=32", "num_steps=20",
                "beta_end=0.5", "sampler=ddim", "inference_steps=5"]) == 0
    monkeypatch.setattr(sys, "argv", ["rescore_held_out.py", "--data", str(synthetic_encoded), "--results",
                                      str(tmp_path / "r"), "--run", f"d={run}"])
    rescore_held_out.main()
    row, = json.loads((tmp_path / "r" / "table.json").read_text())["rows"]
    assert row["exploration"] == "random" and row["executed"] != row["zeros"]
    data, _ = load_encoded([str(synthetic_encoded)])
    assert row["executed"] == rescore_held_out.score(str(run), data)["executed"]  # seeded: the same score again
    monkeypatch.setattr(sys, "argv", ["rescore_held_out.py", "--data", str(synthetic_encoded), "--results",
                                      str(tmp_path / "r"), "--run", str(run)])
    with pytest.raises(SystemExit, match="NAME=RUN"):
        rescore_held_out.main()


def test_commit_points_commits_each_new_point_once(tmp_path):
    import os
    import shutil
    import subprocess

    repo = tmp_path / "repo"
    (repo / "experiments").mkdir(parents=True)
    shutil.copy(pathlib.Path(__file__).parents[1] / "experiments" / "commit_points.sh", repo / "experiments")
    env = {**os.environ, "GIT_AUTHOR_NAME": "t", "GIT_AUTHOR_EMAIL": "t@t", "GIT_COMMITTER_NAME": "t",
           "GIT_COMMITTER_EMAIL": "t@t"}
    git = lambda *a: subprocess.run(["git", *a], cwd=repo, env=env, capture_output=True, text=True, check=True).stdout
    git("init", "-q")
    git("add", "experiments")
    git("commit", "-qm", "start")
    point = repo / "results" / "sample_complexity" / "stack" / "points" / "rpt_25_seed1"
    point.mkdir(parents=True)
    (point / "results.json").write_text(json.dumps({"successes": 3, "episodes": 70, "encoder": {"sha256": "ab" * 32}}))
    (repo / "results" / "sample_complexity" / "stack" / "points" / "half_done").mkdir()  # no results.json yet
    sweep = lambda: subprocess.run(["bash", "experiments/commit_points.sh", "0"], cwd=repo, env=env, timeout=60,
                                   capture_output=True, text=True, check=True)
    sweep()
    sweep()  # nothing new: no second commit
    log = git("log", "--format=%s").splitlines()
    assert log == ["sample_complexity/stack: rpt_25_seed1 (3/70; build abababab)", "start"]
    assert not git("status", "--porcelain", "--", str(point))


def test_cross_robot_headline_points_span_three_training_seeds():
    """Issue 18's rule: the largest demo count's 200+ episodes over 3 training seeds; the rest 100 on one."""
    import argparse

    import cross_robot

    args = argparse.Namespace(demos=[10, 25, 50], inits=["both", "scratch"], seeds=[0], headline_seeds=[0, 1, 2],
                              eval_episodes=100, headline_episodes=70)
    plan = cross_robot.point_plan(args)
    assert plan[:6] == [("both", 10, 0, 100), ("scratch", 10, 0, 100), ("both", 25, 0, 100),
                        ("scratch", 25, 0, 100), ("both", 50, 0, 70), ("scratch", 50, 0, 70)]
    headline = [(init, seed) for init, demos, seed, _ in plan if demos == 50]
    assert headline == [("both", 0), ("scratch", 0), ("both", 1), ("scratch", 1), ("both", 2), ("scratch", 2)]
    assert len(plan) == 4 + 6 and sum(e for i, d, s, e in plan if i == "both" and d == 50) == 210


def test_one_queue_saves_each_job_into_its_own_store(tmp_path):
    """Two tasks' points in one queue (aloha_benchmark): each finished run goes to its task's points."""
    import argparse

    jobs, runs, stores = [], {}, {}
    for task in ("a", "b"):
        run = tmp_path / "work" / task / "rpt"
        done = run / "eval" / "results.json"
        jobs.append(grid.Job(f"{task}_rpt", [grid.Step(
            ["bash", "-c", f"mkdir -p {done.parent} && echo '{{\"task\": \"{task}\"}}' > {done}"], done)]))
        runs[jobs[-1].name], stores[jobs[-1].name] = run, tmp_path / "results" / task / "points"
    args = argparse.Namespace(parallel=2, dry_run=False, report_only=False)
    grid.run_point_jobs(jobs, runs, stores, args, log_dir=tmp_path / "logs")
    for task in ("a", "b"):
        saved = tmp_path / "results" / task / "points" / "rpt" / "results.json"
        assert json.loads(saved.read_text()) == {"task": task}
