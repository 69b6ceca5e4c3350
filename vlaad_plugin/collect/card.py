"""The dataset card (DATASET.md): the paper's Table 1 columns per split, plus the exact config."""

from __future__ import annotations

import json
import os
from collections import Counter
from pathlib import Path

from vlaad_plugin._io import atomic_write_text
from vlaad_plugin.collect.config import CollectConfig
from vlaad_plugin.data.manifest import read_manifest

__all__ = ["card_table", "write_card", "write_stock_card"]


def card_table(records) -> list[dict]:
    """Rows (train, val, test when present, total) with the paper's Table 1 columns, plus normal-clip counts."""
    rows = []
    test = ("test",) if any(r.split == "test" for r in records) else ()
    for split in ("train", "val", *test, None):
        recs = [r for r in records if split is None or r.split == split]
        col = [r for r in recs if r.label == "collision"]
        types = Counter(r.infraction["type"] for r in col if r.infraction)
        normal = [r for r in recs if r.label == "normal"]
        rows.append(
            {
                "split": {"train": "Training", "val": "Validation", "test": "Test", None: "Total"}[
                    split
                ],
                "vehicle": types.get("vehicle", 0),
                "pedestrian": types.get("pedestrian", 0),
                "layout": types.get("layout", 0) + types.get("offroad", 0),
                "collision_clips": len(col),
                # one event per collision, however many cameras filmed it (`-stock` clips)
                "events": len({(r.parent_id or "").replace("-stock-", "-") for r in col}),
                "unique_scenarios": len({r.scenario for r in col}),  # of the collision clips
                "captions": all(r.caption.strip() for r in recs) and bool(recs),
                "frames": sum(r.num_frames or 0 for r in col),
                "normal_clips": len(normal),
                "normal_frames": sum(r.num_frames or 0 for r in normal),
            }
        )
    return rows


def _k(n: int) -> str:
    return f"{n / 1000:.2f}k" if n >= 1000 else str(n)


def write_card(out_dir: str | os.PathLike, config: CollectConfig, shard_entries: dict) -> Path:
    """Write ``out_dir/DATASET.md`` atomically from the manifest and the shard log."""
    out = Path(out_dir)
    records = read_manifest(out / "manifest.jsonl")
    rows = card_table(records)
    stats = [e["stats"] for e in shard_entries.values()]
    fail = [s for s in stats if s.get("role") == "failure"]
    crashed = sum(1 for s in fail if s.get("collision"))
    dropped = sum(int(s.get("dropped_cuts", 0)) for s in stats)
    sim_s = sum(float(s.get("sim_s", 0.0)) for s in stats)
    frames = sum(int(s.get("episode_frames", 0)) for s in stats)
    expert_eps = [s for s in stats if s.get("role") == "normal"]
    expert_crashes = sum(1 for s in expert_eps if s.get("collision"))
    train_sc = sorted({r.scenario for r in records if r.split == "train"})
    val_sc = sorted({r.scenario for r in records if r.split == "val"})
    test_sc = sorted({r.scenario for r in records if r.split == "test"})
    lines = [
        f"# highway-Collide ({config.name})",
        "",
        "Collision and normal driving clips collected in highway-env by `vlaad collect` "
        "(vlaad-plugin), the highway-env analogue of CARLA-Collide. Collision clips are the "
        f"naturally occurring failures of the failing agent (`{config.failing_agent}`); normal "
        "clips are driven by the privileged expert"
        + (
            f" and cut from the failing agent's collision-free stretches (up to "
            f"{config.failing_normal_clips} per episode, ending >= 2 s before any collision)"
            if config.failing_normal_clips
            else ""
        )
        + ". Frames are top-down RGB "
        + _camera_text(config)
        + f" at {config.frame_hz:g} Hz (control ticks at "
        f"{config.control_hz} Hz, physics at {config.simulation_hz} Hz), {config.clip_frames} frames "
        "per clip, stored losslessly.",
        "",
        *_clip_tables(
            rows,
            "Lay. Coll. counts static obstacles (stalled objects, the ramp-end barrier) and "
            "leaving the road (the roadside stops the car). " + _cuts_text(config),
        ),
        "## Collection",
        "",
        f"- collision events: {rows[-1]['events']} ({crashed} from {len(fail)} failing-agent "
        f"episodes, {expert_crashes} from expert episodes); {dropped} cuts dropped at episode "
        "boundaries",
        f"- expert episodes: {len(expert_eps)} ({expert_crashes} ended in a collision; their clips stop 2 s before it)",
        f"- simulated: {sim_s:.0f} s of driving, {frames} frames rendered",
        f"- training scenario configurations: {', '.join(train_sc) or '-'}",
        f"- validation scenario configurations (never in training): {', '.join(val_sc) or '-'}",
        *(
            [
                f"- test scenario configurations (never in training; seeds disjoint from "
                f"validation): {', '.join(test_sc)}"
            ]
            if test_sc
            else []
        ),  # fmt: skip
        "- splits are by scenario configuration and seed, never by clip",
        "",
    ]
    return _write(out, lines, config)


def write_stock_card(out_dir: str | os.PathLike, config, crashes: dict, cuts_dropped: int) -> Path:
    """Write ``out_dir/DATASET.md`` of a `vlaad collect-stock` collection (``config``: its
    `StockCollectConfig`) atomically from its manifest, the crashes per split and env
    (``{split: {env_id: [crashed, episodes]}}``) and the collision cuts dropped."""
    out = Path(out_dir)
    records = read_manifest(out / "manifest.jsonl")
    rows = card_table(records)
    sizes: dict[str, set] = {}
    for r in records:
        sizes.setdefault(r.scenario, set()).add("x".join(map(str, r.meta["frame_size"])))
    seeds = {s: getattr(config, f"{s}_seeds") for s in ("train", "val", "test")}
    lines = [
        "# Stock highway-env clips (`vlaad collect-stock`)",
        "",
        "Collision and normal driving clips from highway-env's own registered envs, as "
        '`gym.make(env_id, render_mode="rgb_array")` gives them, filmed by their own viewer ('
        + ", ".join(f"{e} {'/'.join(sorted(v))}" for e, v in sorted(sizes.items()))
        + f") at 4 Hz{_scaling_text(config)}, {config.clip_frames} frames per clip, stored "
        "losslessly. Every episode of "
        f"every split has the same driver (`{config.driver}`), so a collision clip and a normal "
        "clip differ in how the episode went, never in who drove.",
        "",
        *_clip_tables(rows, _cuts_text(config)),
        "## Collection",
        "",
        *(
            f"- {split} crashes: "
            + ", ".join(f"{e} {c}/{n} episodes" for e, (c, n) in envs.items())
            for split, envs in crashes.items()
        ),
        f"- collision events: {rows[-1]['events']}; {cuts_dropped} collision cuts dropped (a "
        "crash too early for them)",
        "- reset seeds per env: "
        + ", ".join(f"{s} {a}-{a + n - 1}" for s, (a, n) in seeds.items() if n),
        "- splits are by seed, never by clip",
        "",
    ]
    return _write(out, lines, config)


def _scaling_text(config) -> str:
    lo, hi = config.scaling_range
    if (lo, hi) == (1.0, 1.0):
        return ""
    return f", its scaling drawn log-uniformly per episode from {lo:g}-{hi:g} × the stock value"


def _cuts_text(config) -> str:
    lo, hi = config.base_range_s
    return (
        f"Each collision event gives one base clip (collision between {lo} s and {hi} s) and up "
        f"to {config.augment} re-cuts with the collision at a uniform position in "
        f"[{config.aug_range[0]}, {config.aug_range[1]}] of the clip."
    )


def _clip_tables(rows: list[dict], note: str) -> list[str]:
    """The collision table (the paper's Table 1 columns), ``note`` under it, the normal table."""
    lines = [
        "## Collision clips (the paper's Table 1 columns)",
        "",
        "| Split | Veh. Coll. | Ped. Coll. | Lay. Coll. | Total Clips | Unique Scenarios | "
        "Captions | Frames |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        tick = "yes" if r["captions"] else "no"
        lines.append(
            f"| {r['split']} | {r['vehicle']} | {r['pedestrian']} | {r['layout']} | "
            f"{r['collision_clips']} | {r['unique_scenarios']} | {tick} | {_k(r['frames'])} |"
        )
    lines += ["", note, "", "## Normal clips", "", "| Split | Normal Clips | Frames |",
              "|---|---|---|"]  # fmt: skip
    lines += [f"| {r['split']} | {r['normal_clips']} | {_k(r['normal_frames'])} |" for r in rows]
    return [*lines, ""]


def _write(out: Path, lines: list[str], config) -> Path:
    """``lines`` and the exact config, as ``out/DATASET.md`` (atomically)."""
    lines += ["## Exact collection config", "", "```json",
              json.dumps(config.to_dict(), indent=2, sort_keys=True), "```", ""]  # fmt: skip
    path = out / "DATASET.md"
    atomic_write_text(path, "\n".join(lines))
    return path


def _camera_text(config) -> str:
    """The frames' camera(s), for the card's first paragraph."""
    sim = f"{config.frame_size}x{config.frame_size}"
    if config.camera == "sim":
        return sim
    lo, hi = config.camera_scaling_range
    stock = (
        "highway-env's stock viewer (clip ids with `-stock`; highway / merge 150x600, "
        "roundabout / intersection 600x600"
        + (f", scaling x[{lo:g}, {hi:g}]" if (lo, hi) != (1.0, 1.0) else "")
        + (
            f", centering jitter +-{config.camera_centering_jitter:g}"
            if config.camera_centering_jitter
            else ""
        )
        + "; the camera of each clip is in its meta)"
    )
    return stock if config.camera == "stock" else f"{sim} (own render) and {stock}"
