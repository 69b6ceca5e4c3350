"""`benchmarks/summarize_cameras.py`: joining a benchmark split by renders, merging scorers."""

from __future__ import annotations

import copy

import pytest
from benchmark_scripts import benchmark

summarize = benchmark("summarize_cameras")


def _render(auc: float, episodes: int = 8, crashes: int = 3) -> dict:
    return {"episodes": episodes, "crashes": crashes, "pre_impact_auc": auc, "pre_impact_ap": 0.1}


def _result(renders: dict, *, sim: bool, stock: bool, scorer: str = "s") -> dict:
    return {
        "command": "benchmarks/bench_cameras.py ...",
        "horizon_s": 2.0,
        "own_render_size": 128,
        "drivers": "matched",
        "lapse": {"grace_s": 3.0},
        "stock_envs": ["roundabout-v0"] if stock else [],
        "seeds": {
            "stock": [1000, 1095] if stock else [1000, 999],
            "sim": [9, 24] if sim else [9, 8],
        },  # fmt: skip
        "versions": {"vlaad_plugin": "0"},
        "scorers": {
            scorer: {"path": "/x", "threshold": 0.5, "trained_on": "t", "renders": renders}
        },  # fmt: skip
        "seconds": 10.0,
    }


def test_concat_joins_disjoint_renders_as_one_run_would_have_written_them():
    sim = _result({"vlaad_plugin.sim, own render": _render(0.6)}, sim=True, stock=False)
    stock = _result({"roundabout-v0 stock default": _render(0.5)}, sim=False, stock=True)
    joined = summarize.concat([sim, stock])
    assert list(joined["scorers"]["s"]["renders"]) == [
        "vlaad_plugin.sim, own render",
        "roundabout-v0 stock default",
    ]
    assert joined["seeds"] == {"sim": [9, 24], "stock": [1000, 1095]}
    assert joined["seconds"] == 20.0 and len(joined["command"]) == 2
    # the joined file merges with another scorer's run on the same episodes
    other = _result({"vlaad_plugin.sim, own render": _render(0.7),
                     "roundabout-v0 stock default": _render(0.4)}, sim=True, stock=True,
                    scorer="o")  # fmt: skip
    merged = summarize.merge([other, joined], {})
    assert "| roundabout-v0 stock default | 8 | 3 | 0.40 / 0.10 | 0.50 / 0.10 |" in (
        summarize.table(merged)
    )
    with pytest.raises(ValueError, match="more than one file"):
        summarize.concat([sim, copy.deepcopy(sim)])
    with pytest.raises(ValueError, match=r"differ in \['drivers'\]"):
        summarize.concat([sim, {**stock, "drivers": "split"}])
    shifted = copy.deepcopy(stock)
    shifted["seeds"]["stock"] = [2000, 2095]
    with pytest.raises(ValueError, match="different stock seeds"):
        summarize.concat([stock, _result({"x stock default": _render(0.5)}, sim=False,
                                         stock=True), shifted])  # fmt: skip
    with pytest.raises(ValueError, match="different episodes"):
        summarize.merge([other, {**joined, "drivers": "split"}], {})
