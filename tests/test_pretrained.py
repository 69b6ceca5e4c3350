"""The scorers that ship with the package (`vlaad_plugin.pretrained`): names, resolution, loading
by name offline, `vlaad evaluate --run highway-embedded`, `vlaad demo --scorers shipped`, and the
second and third, `highway-cameras` and `highway-stock`, on highway-env's stock frames; the build's
recipes and checks."""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from vlaad_plugin import RiskToken, VLAADScorer, pretrained
from vlaad_plugin.cli import main
from vlaad_plugin.config import ScorerConfig
from vlaad_plugin.frames import FRAME_STATS_KEY, ForeignFramesWarning
from vlaad_plugin.pipeline import cli as demo_cli
from vlaad_plugin.pipeline import stages as S
from vlaad_plugin.pipeline.presets import PRESETS
from vlaad_plugin.pipeline.run import scorers_stage_for
from vlaad_plugin.pipeline.rundir import RunDir
from vlaad_plugin.pretrained import build, recipes
from vlaad_plugin.training.synthetic import write_synthetic_manifest

torch.set_num_threads(1)

NAME = "highway-embedded"
CAMERAS = "highway-cameras"
STOCK = "highway-stock"
SHIPPED = (NAME, CAMERAS, STOCK)
SIM_RENDER = (NAME, CAMERAS)  # the shipped scorers trained on the project's own render


@pytest.fixture(scope="module")
def sim_frames():
    """24 frames `(24, 128, 128, 3)` of the project's own render (a held-out seed)."""
    pytest.importorskip("highway_env")
    from vlaad_plugin.sim.env import make_env, render_frame

    env = make_env("highway", seed=11, frame_size=128, observation="none", control_hz=4,
                   frame_hz=4, simulation_hz=8)  # fmt: skip
    env.reset(seed=11)
    frames = []
    for _ in range(24):
        frames.append(render_frame(env))
        _, _, terminated, truncated, _ = env.step(np.zeros(2, dtype=np.float32))
        if terminated or truncated:
            env.reset(seed=12)
    env.close()
    return np.stack(frames)


def _foreign(token, frames, ticks: int = 40) -> list[str]:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for t in range(ticks):
            token.step(frames[t % len(frames)])
    return [str(w.message) for w in caught if issubclass(w.category, ForeignFramesWarning)]


@pytest.mark.parametrize("name", SHIPPED)
def test_names_and_resolve_a_name(name):
    assert set(SHIPPED) <= set(pretrained.names()) and pretrained.DEFAULT == NAME
    path = pretrained.resolve(name)
    assert path.is_dir() and path.name == name
    for file in ("config.json", "model.safetensors", "CARD.md", "metrics.json", "streaming.md"):
        assert (path / file).is_file(), file
    for variant in recipes.RECIPES[name].shipped_heads:
        assert (path / "heads" / f"{variant}_seed0.safetensors").is_file(), variant
    assert pretrained.shipped_name(name) == name


def test_resolve_a_directory_and_bad_input(tmp_path, monkeypatch):
    assert pretrained.resolve(tmp_path) == tmp_path
    assert pretrained.shipped_name(tmp_path) is None
    monkeypatch.chdir(tmp_path)
    (tmp_path / NAME).mkdir()  # an existing directory wins over the shipped name
    assert pretrained.resolve(NAME) == Path(NAME) and pretrained.shipped_name(NAME) is None
    (tmp_path / "file.txt").write_text("x")
    for bad in ("no-such-scorer", tmp_path / "missing", "file.txt", ""):
        with pytest.raises(ValueError, match=r"expected a scorer directory .*'highway-embedded'"):
            pretrained.resolve(bad)
    with pytest.raises(ValueError, match="not a shipped scorer"):
        pretrained.shipped_info("nope")


def test_shipped_config_records_frame_stats_and_what_it_is():
    document = json.loads((pretrained.resolve(NAME) / "config.json").read_text())
    stats = document[FRAME_STATS_KEY]
    assert (stats["frame_height"], stats["frame_width"]) == (128, 128)
    assert stats["source"] == "top-down renders of vlaad_plugin.sim" and stats["embeddings"] > 0
    info = pretrained.shipped_info(NAME)
    assert info["name"] == NAME and isinstance(info["version"], int)
    assert "pretrained.build" in info["command"]
    assert document["provenance"]["variant"] == "no_adapter"


def test_the_camera_scorer_records_one_family_per_camera_and_how_it_was_made():
    document = json.loads((pretrained.resolve(CAMERAS) / "config.json").read_text())
    stats = document[FRAME_STATS_KEY]
    assert stats["version"] == 2
    sizes = [(f["frame_height"], f["frame_width"]) for f in stats["families"]]
    assert sizes == [(128, 128), (150, 600), (600, 600)]
    info = pretrained.shipped_info(CAMERAS)
    assert info["name"] == CAMERAS and info["command"] == recipes.RECIPES[CAMERAS].command
    assert "--name highway-cameras" in info["command"]
    assert info["train_args"] == list(recipes.RECIPES[CAMERAS].train_args)
    assert document["provenance"]["variant"] == "anticipation_mil"
    assert document["config"].get("wide_frames", "letterbox") == "letterbox"


@pytest.mark.parametrize("name", SHIPPED)
def test_scorer_loads_by_name_offline_and_records_it(name, sim_frames, monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    scorer = VLAADScorer.from_pretrained(name)
    assert scorer.provenance["loaded_as"] == name
    assert scorer.provenance["shipped"] == pretrained.shipped_info(name)
    assert scorer.frame_stats is not None  # the token's foreign-frame check is active
    p = scorer.predict_proba(sim_frames[None, :8])
    assert p.shape == (1,) and np.isfinite(p).all() and 0 <= p[0] <= 1


def test_stock_highway_frames_pass_the_camera_scorer_and_warn_on_the_sim_only_one(
    stock_highway_frames,
):
    """A plain `gym.make("highway-fast-v0", render_mode="rgb_array")` agent's frames: the scorer
    trained on both cameras takes them silently (and gives a finite risk); the sim-only default
    says they are foreign."""
    token = RiskToken.from_pretrained(CAMERAS, frame_stride=1)
    assert _foreign(token, stock_highway_frames) == []
    assert token.frame_check.checks >= 9 and np.isfinite(float(token.step(stock_highway_frames[0])))
    caught = _foreign(RiskToken.from_pretrained(NAME, frame_stride=1), stock_highway_frames)
    assert len(caught) == 1 and caught[0].startswith("frames are 150×600, trained on 128×128")


def test_the_stock_scorer_is_new_heads_on_the_camera_scorers_frozen_backbone():
    document = json.loads((pretrained.resolve(STOCK) / "config.json").read_text())
    sizes = [(f["frame_height"], f["frame_width"]) for f in document[FRAME_STATS_KEY]["families"]]
    assert sizes == [(150, 600), (600, 600)]  # the four stock envs' two viewer sizes
    info = pretrained.shipped_info(STOCK)
    assert info["train_args"] == list(recipes.RECIPES[STOCK].train_args)
    assert "--name highway-stock" in info["command"]
    stock, cameras = VLAADScorer.from_pretrained(STOCK), VLAADScorer.from_pretrained(CAMERAS)
    torch.testing.assert_close(
        stock.video_encoder.state_dict(), cameras.video_encoder.state_dict(), rtol=0, atol=0
    )


def test_stock_env_frames_pass_the_stock_scorer_and_the_sim_render_warns(
    stock_highway_frames, sim_frames
):
    """highway-fast-v0 (150 x 600) and roundabout-v0 (600 x 600) renders are what it was
    trained on (silent); the project's own 128 px render is not (one warning, naming both)."""
    from vlaad_plugin.collect import stock_episode

    roundabout = stock_episode("roundabout-v0", 7, max_frames=6, driver="idm").frames
    assert roundabout.shape[1:] == (600, 600, 3)
    token = RiskToken.from_pretrained(STOCK, frame_stride=1)
    assert _foreign(token, stock_highway_frames) == []
    assert np.isfinite(float(token.step(stock_highway_frames[0])))
    checked = token.frame_check.checks
    token.reset()  # another frame size: a new stream, checked again
    assert _foreign(token, roundabout, ticks=12) == []
    assert token.frame_check.checks >= checked + 8
    caught = _foreign(RiskToken.from_pretrained(STOCK, frame_stride=1), sim_frames)
    assert len(caught) == 1 and caught[0].startswith("frames are 128×128, trained on 150×600")
    assert "600×600" in caught[0]


def test_the_camera_scorer_exports_for_the_stock_viewer_and_matches_torch(
    stock_highway_frames, tmp_path
):
    """The deployment path of a stock-camera user: an ONNX graph for 150 × 600 frames (a graph
    takes one frame size) gives the torch token's risk and keeps the check silent."""
    pytest.importorskip("onnxruntime")
    path = tmp_path / "cameras.onnx"
    VLAADScorer.from_pretrained(CAMERAS).export_onnx(path, frame_size="150x600")
    onnx_token = RiskToken.from_onnx(path, frame_stride=1)
    torch_token = RiskToken.from_pretrained(CAMERAS, frame_stride=1)
    with warnings.catch_warnings():
        warnings.simplefilter("error", ForeignFramesWarning)
        for frame in stock_highway_frames:
            a, b = float(onnx_token.step(frame)), float(torch_token.step(frame))
            assert abs(a - b) < 1e-4


def test_noise_still_warns_on_the_camera_scorer():
    noise = np.random.default_rng(0).integers(0, 256, (4, 150, 600, 3), dtype=np.uint8)
    caught = _foreign(RiskToken.from_pretrained(CAMERAS, frame_stride=1), noise, ticks=8)
    assert len(caught) == 1 and "colours differ" in caught[0]


@pytest.mark.parametrize("name", SIM_RENDER)
def test_token_loads_by_name_and_gives_a_finite_risk_without_warning(name, sim_frames):
    token = RiskToken.from_pretrained(name, frame_stride=5)
    assert token.frame_check is not None
    with warnings.catch_warnings():
        warnings.simplefilter("error", ForeignFramesWarning)
        risks = [float(token.step(sim_frames[t // 5])) for t in range(40)]
    assert np.isfinite(risks).all() and all(0.0 <= r <= 1.0 for r in risks)
    assert token.stats["backbone_calls"] == 8


def test_missing_directory_message_names_the_shipped_scorers(tmp_path):
    with pytest.raises(ValueError, match="config.json is missing.*highway-embedded"):
        VLAADScorer.from_pretrained(tmp_path)


@pytest.mark.parametrize("name", SHIPPED)
def test_card_quotes_the_shipped_streaming_metrics(name):
    root, recipe = pretrained.resolve(name), recipes.RECIPES[name]
    card = (root / "CARD.md").read_text()
    stream = json.loads((root / "metrics.json").read_text())["streaming"]
    means = stream["variants"][recipe.main_variant]["mean_std"]
    assert f"{means['window_auc']['mean']:.3f}" in card
    assert f"{means['window_ap']['mean']:.3f}" in card
    texts = (
        recipe.collect_command,
        recipe.command,
        recipe.frames,
        recipe.why,
        recipe.determinism,
        recipe.frames_limit,
        "Known limits",
        "not supported",
    )
    for needed in texts:  # the card is current with its recipe
        assert needed in card, needed
    cameras = stream["variants"][recipe.main_variant]["per_seed"][0].get("per_camera") or {}
    for camera, m in cameras.items():  # the per-camera table of a multi-camera scorer
        row = f"| {camera} | {m['n_collision_events']} | {m['n_collision_free']} | "
        assert f"{row}{m['window_auc']:.3f} |" in card, camera
    assert (name in (CAMERAS, STOCK)) == bool(cameras)  # the multi-camera ones


def test_evaluate_a_shipped_name_writes_a_copy(tmp_path, capsys):
    manifest = write_synthetic_manifest(tmp_path / "ds", 3, 3, length=12, size=128, seed=0)
    shipped = pretrained.resolve(NAME) / "metrics.json"
    before = shipped.read_bytes()
    out = tmp_path / "eval"
    argv = ["evaluate", "--run", NAME, "--manifest", str(manifest), "--out", str(out),
            "--split", "all", "--no-streaming", "--no-plots", "--quiet", "--threads", "1"]  # fmt: skip
    assert main(argv) == 0
    last = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert last["n_clips"] == 6 and last["split"] == "all"
    assert json.loads((out / "metrics.json").read_text())["n_clips"] == 6
    assert shipped.read_bytes() == before  # the installed copy is never written


def test_cli_errors_list_the_shipped_names(tmp_path, capsys):
    assert main(["export", "no-such-scorer", str(tmp_path / "x.onnx")]) == 2
    assert "highway-embedded" in capsys.readouterr().err
    argv = ["evaluate", "--run", "no-such-run", "--manifest", str(tmp_path / "m.jsonl")]
    assert main(argv) == 2
    assert "highway-embedded" in capsys.readouterr().err


def test_demo_scorers_flag_defaults_to_training():
    parser = argparse.ArgumentParser()
    demo_cli.add_arguments(parser)
    assert parser.parse_args([]).scorers == "train"
    assert parser.parse_args(["--scorers", "shipped"]).scorers == "shipped"
    assert parser.parse_args(["--scorers", "highway-cameras"]).scorers == "highway-cameras"
    assert S.scorers_source("shipped") == pretrained.DEFAULT and S.scorers_source("train") is None
    assert S.scorers_source("highway-cameras") == "highway-cameras"
    with pytest.raises(ValueError, match="or a `vlaad train` run directory"):
        S.scorers_source("no-such-scorer")


def test_shipped_scorers_stage_writes_both_demo_scorers(tmp_path):
    info = S.shipped_scorers_stage(tmp_path)
    dirs = S.scorer_dirs(tmp_path)
    mil, vlaad = (
        VLAADScorer.from_pretrained(dirs["vlaad_mil"]),
        VLAADScorer.from_pretrained(dirs["vlaad"]),
    )
    assert (mil.provenance["variant"], mil.provenance["mil"]) == ("full", True)
    assert (vlaad.provenance["variant"], vlaad.provenance["mil"]) == ("no_mil", False)
    assert mil.provenance["shipped"]["name"] == NAME and mil.frame_stats is not None
    torch.testing.assert_close(
        mil.video_encoder.state_dict(), vlaad.video_encoder.state_dict(), rtol=0, atol=0
    )
    assert info["source"] == "shipped" and info["shipped"]["name"] == NAME
    for row in ("vlaad_mil", "vlaad"):
        entry = info["open_loop"][row]
        assert 0 <= entry["auc"] <= 1 and entry["split"].startswith("shipped")
        assert entry["split_counts"]["collision_events"] > 0
        assert entry["streaming"]["window_auc"] is not None


def test_scorers_from_another_source_are_refused_unless_redone(tmp_path):
    run = RunDir(tmp_path, PRESETS["smoke"], S.STAGES, None, lambda _: None)
    assert callable(scorers_stage_for(run, "shipped", PRESETS["smoke"], None, 0, False))
    run.stage("scorers", lambda: {"open_loop": {}})  # trained scorers (no "source": train)
    with pytest.raises(ValueError, match="--redo scorers"):
        scorers_stage_for(run, "shipped", PRESETS["smoke"], None, 0, False)
    with pytest.raises(ValueError, match="scorers: expected one of"):
        scorers_stage_for(run, "bought", PRESETS["smoke"], None, 0, False)


def test_a_run_with_one_shipped_scorer_refuses_another(tmp_path):
    run = RunDir(tmp_path, PRESETS["smoke"], S.STAGES, None, lambda _: None)
    run.stage("scorers", lambda: S.shipped_scorers_stage(tmp_path))  # the default's heads
    for same in ("shipped", pretrained.DEFAULT):
        assert callable(scorers_stage_for(run, same, PRESETS["smoke"], None, 0, False))
    with pytest.raises(ValueError, match=f"from --scorers {pretrained.DEFAULT}; .*--redo scorers"):
        scorers_stage_for(run, "highway-cameras", PRESETS["smoke"], None, 0, False)
    with pytest.raises(ValueError, match="--redo scorers"):
        scorers_stage_for(run, "train", PRESETS["smoke"], None, 0, False)


def test_the_demo_takes_the_heads_of_a_named_shipped_scorer(tmp_path):
    info = S.shipped_scorers_stage(tmp_path, "highway-cameras")
    mil = VLAADScorer.from_pretrained(S.scorer_dirs(tmp_path)["vlaad_mil"])
    assert mil.provenance["shipped"]["name"] == info["shipped"]["name"] == "highway-cameras"
    assert (mil.provenance["variant"], mil.provenance["mil"]) == ("full", True)


def test_the_demo_takes_the_heads_of_a_vlaad_train_run_directory(tmp_path):
    src = tmp_path / "trained"  # any `vlaad train` run: here a copy of a shipped scorer's
    shutil.copytree(pretrained.resolve("highway-cameras"), src)
    assert S.scorers_source(str(src)) == str(src.resolve())
    run = RunDir(tmp_path / "demo", PRESETS["smoke"], S.STAGES, None, lambda _: None)
    info = run.stage("scorers", scorers_stage_for(run, str(src), PRESETS["smoke"], None, 0, False))
    assert info["source"] == "directory" and info["directory"] == str(src.resolve())
    assert "shipped" not in info and info["provenance"]["variant"] == "anticipation_mil"
    mil = VLAADScorer.from_pretrained(S.scorer_dirs(tmp_path / "demo")["vlaad_mil"])
    assert (mil.provenance["variant"], mil.provenance["mil"]) == ("full", True)
    assert info["open_loop"]["vlaad_mil"]["split"] == f"{src} test"
    assert callable(scorers_stage_for(run, str(src), PRESETS["smoke"], None, 0, False))
    with pytest.raises(ValueError, match=f"from --scorers {src.resolve()}; .*--redo scorers"):
        scorers_stage_for(run, "highway-cameras", PRESETS["smoke"], None, 0, False)
    (src / "heads" / "no_mil_seed0.safetensors").unlink()
    with pytest.raises(
        ValueError, match=r"seed-0 heads \['full', 'no_mil'\].*missing \['no_mil'\]"
    ):
        S.scorers_source(str(src))


def test_build_refuses_another_collection_or_variant_or_a_foreign_out_dir(tmp_path, capsys):
    (tmp_path / "collect_config.json").write_text(json.dumps({"name": "quick", "seed": 0}))
    argv = ["--out", str(tmp_path / "o"), "--work", str(tmp_path),
            "--manifest", str(tmp_path / "manifest.jsonl")]  # fmt: skip
    assert build.main(argv) == 2
    err = capsys.readouterr().err
    assert "preset 'quick' seed 0 (fields [" in err
    assert "highway-embedded is trained on `vlaad collect --preset medium --seed 0`" in err
    run = tmp_path / "run"
    scorer = VLAADScorer(ScorerConfig.tiny(), seed=0)
    scorer.provenance = {"variant": "full"}
    scorer.save_pretrained(run)
    with pytest.raises(ValueError, match="main variant 'full', expected 'no_adapter'"):
        build.package(run, tmp_path / "o")
    with pytest.raises(ValueError, match="main variant 'full', expected 'anticipation_mil'"):
        build.package(run, tmp_path / "o", recipes.RECIPES[CAMERAS])
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "keep.txt").write_text("x")
    with pytest.raises(ValueError, match="is not a shipped scorer; not replacing it"):
        build.package(pretrained.resolve(NAME), tmp_path / "busy")
    assert (tmp_path / "busy" / "keep.txt").is_file()


def test_recipes_collect_what_their_commands_say():
    embedded, cameras, stock = (recipes.RECIPES[n].collect_config() for n in SHIPPED)
    assert (embedded.name, embedded.seed, embedded.camera) == ("medium", 0, "sim")
    assert (cameras.name, cameras.seed, cameras.camera) == ("large", 0, "mixed")
    assert cameras.camera_scaling_range == (0.8, 1.25) and cameras.camera_centering_jitter == 0.05
    assert cameras.record_oracle  # the oracle objective's target
    assert embedded.differing_fields(embedded.to_dict()) == []
    assert cameras.differing_fields(embedded.to_dict()) == sorted(
        ["name", "camera", "camera_scaling_range", "camera_centering_jitter", "record_oracle",
         "failure_episodes", "val_failure_episodes", "test_failure_episodes"]
    )  # fmt: skip
    assert stock.env_ids == ("highway-fast-v0", "merge-v0", "roundabout-v0", "intersection-v0")
    assert (stock.train_seeds, stock.val_seeds, stock.test_seeds) == ((3000, 96), (4000, 24),
                                                                     (5000, 24))  # fmt: skip
    assert stock.differing_fields(stock.to_dict()) == []
    assert stock.differing_fields({**stock.to_dict(), "augment": 3}) == ["augment"]
    assert recipes.RECIPES[STOCK].collect_command.startswith("vlaad collect-stock --train-seeds")
    with pytest.raises(ValueError, match="collector must be one of"):
        dataclasses.replace(recipes.RECIPES[STOCK], collector="collect-dashcam")


def test_a_recipe_names_its_main_head_once():
    for name, recipe in recipes.RECIPES.items():
        config = json.loads((pretrained.resolve(name) / "config.json").read_text())
        main = recipe.main_variant  # read off --main: the flag is its only home
        assert main == config["provenance"]["variant"] == recipe.shipped_heads[0]
    cameras = recipes.RECIPES[CAMERAS]
    flags = tuple(a for a in cameras.train_args if a not in ("--main", "anticipation_mil"))
    with pytest.raises(ValueError, match="one --main"):
        dataclasses.replace(cameras, train_args=flags)
    with pytest.raises(ValueError, match="must start with the main head"):
        dataclasses.replace(cameras, shipped_heads=("full", "anticipation_mil"))


def _finished_run(tmp_path: Path, recipe, train_args, argv0=("vlaad", "train")) -> Path:
    """A run directory whose run.json says how it was trained, on a collection (only its
    collect_config.json) made by the recipe's `vlaad collect` command."""
    data = tmp_path / "data"
    data.mkdir(exist_ok=True)
    (data / "collect_config.json").write_text(json.dumps(recipe.collect_config().to_dict()))
    run = tmp_path / "run"
    run.mkdir(exist_ok=True)
    argv = [*argv0, "--manifest", str(data / "manifest.jsonl"), "--out", str(run), *train_args]
    (run / "run.json").write_text(json.dumps({"argv": argv, "manifest": str(data / "m.jsonl")}))
    return run


def test_a_finished_run_is_packaged_only_if_the_recipe_made_it(tmp_path, capsys):
    recipe = recipes.RECIPES[CAMERAS]
    run = _finished_run(tmp_path, recipe, recipe.train_args)
    build.check_run(run, recipe)  # the recipe's flags (in any order) on its collection: accepted
    reordered = ("--quiet", *(a for a in recipe.train_args if a != "--quiet"))
    build.check_run(_finished_run(tmp_path, recipe, reordered), recipe)
    other = [a if a != "1500" else "600" for a in recipe.train_args]
    with pytest.raises(ValueError, match=r"other `vlaad train` flags \(\['backbone_steps'\]"):
        build.check_run(_finished_run(tmp_path, recipe, other), recipe)
    with pytest.raises(ValueError, match=r"\['--frobnicate'\] differ"):  # an unknown flag
        build.check_run(
            _finished_run(tmp_path, recipe, [*recipe.train_args, "--frobnicate"]), recipe
        )
    with pytest.raises(ValueError, match="not a `vlaad train` command line"):
        build.check_run(_finished_run(tmp_path, recipe, recipe.train_args, ("-c",)), recipe)
    run = _finished_run(tmp_path, recipe, recipe.train_args)
    (tmp_path / "data" / "collect_config.json").write_text(
        json.dumps(recipes.RECIPES[NAME].collect_config().to_dict())
    )
    argv = ["--name", CAMERAS, "--run", str(run), "--out", str(tmp_path / "o"),
            "--work", str(tmp_path)]  # fmt: skip
    assert build.main(argv) == 2
    assert "highway-cameras is trained on `vlaad collect --preset large" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_train_heads_on_the_shipped_backbone(tmp_path):
    manifest = write_synthetic_manifest(tmp_path / "ds", 4, 4, length=12, size=128, seed=1)
    out = tmp_path / "run"
    argv = ["train", "--manifest", str(manifest), "--out", str(out), "--backbone", NAME,
            "--variants", "no_text", "--main", "no_text", "--seeds", "1", "--epochs", "2",
            "--no-streaming", "--no-plots", "--quiet", "--threads", "1"]  # fmt: skip
    assert main(argv) == 0
    trained, shipped = VLAADScorer.from_pretrained(out), VLAADScorer.from_pretrained(NAME)
    torch.testing.assert_close(
        trained.video_encoder.state_dict(), shipped.video_encoder.state_dict(), rtol=0, atol=0
    )
