"""The diagnosis rows' risks and agents: oracle column, placebo derangements, swapped tokens."""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np
import pytest

from vlaad_plugin.closedloop.progress import RouteGoal
from vlaad_plugin.closedloop.rollout import RolloutConfig, run_episode
from vlaad_plugin.closedloop.routes import Route, episode_seed
from vlaad_plugin.placebo import placebo_risk
from vlaad_plugin.recipes.diagnosis import (
    DIAGNOSIS_ROWS,
    ORACLE_COLUMN,
    SwappedTokenAgentFactory,
    diagnosis_risk,
    parse_rows,
    placebo_seed,
    write_placebo_traces,
)

CONFIG = RolloutConfig(frame_size=32)
ROUTE = Route("highway", 0, 3, 2.0, RouteGoal("ahead", 1000.0))


def test_parse_rows():
    assert parse_rows("all") == DIAGNOSIS_ROWS
    assert parse_rows(None) == parse_rows("none") == parse_rows("") == ()
    assert parse_rows("baseline_oracle_shield,finetune_oracle") == (
        "finetune_oracle",
        "baseline_oracle_shield",
    )
    with pytest.raises(ValueError, match="unknown diagnosis row"):
        parse_rows(["finetune_oracle", "shield"])


def test_diagnosis_risk_oracle_column_and_placebo():
    data = {"episode": np.array([0, 0, 1, 1, 2, 2]), ORACLE_COLUMN: np.linspace(0, 1, 6)}
    assert diagnosis_risk("oracle", data).tolist() == pytest.approx(np.linspace(0, 1, 6))
    with pytest.raises(KeyError, match="redo finetune_data"):
        diagnosis_risk("oracle", {"episode": data["episode"]})
    mil = np.array([0.1, 0.2, 0.3, 0.4, 0.5, 0.6], np.float32)
    got = diagnosis_risk("placebo", data, mil_risk=mil, seed=3)
    assert np.array_equal(got, placebo_risk(mil, data["episode"], placebo_seed(3)))
    with pytest.raises(ValueError, match="mil_risk"):
        diagnosis_risk("placebo", data)
    with pytest.raises(ValueError, match="expected 'oracle' or 'placebo'"):
        diagnosis_risk("lidar", data)


def test_placebo_traces_are_another_episodes(tmp_path):
    donors = [{"episode_seed": s, "risk": [s / 10.0] * 3} for s in (1, 2, 3, 4)]
    info = write_placebo_traces(donors, tmp_path / "t.json", seed=0)
    traces = json.loads((tmp_path / "t.json").read_text())
    assert info["episodes"] == 4 and sorted(traces) == ["1", "2", "3", "4"]
    for k, v in traces.items():
        assert v != [int(k) / 10.0] * 3
    assert sorted(v[0] for v in traces.values()) == [0.1, 0.2, 0.3, 0.4]
    with pytest.raises(ValueError, match="no recorded risk"):
        write_placebo_traces([{"episode_seed": 1, "risk": []}, *donors[1:]], tmp_path / "u", 0)


class TokenAgent:
    """A token-row agent: steps its token every tick, keeps the risks it saw."""

    def __init__(self):
        self.token = "a RiskToken the swap replaces"
        self.seen = []

    def reset(self):
        self.token.reset()

    def act(self, env, frame):
        self.seen.append(float(self.token.step(frame)))
        return np.zeros(2, np.float32)


@dataclass(frozen=True)
class TokenAgentFactory:
    def build(self):
        return TokenAgent()


def test_swapped_oracle_agent_in_closed_loop():
    agent = SwappedTokenAgentFactory(TokenAgentFactory(), "oracle").build()
    rec = run_episode(agent, ROUTE, 0, CONFIG)
    assert rec["ticks"] > 0 and len(rec["risk"]) == rec["ticks"]
    assert rec["risk"] == [round(r, 5) for r in agent.agent.seen]  # the oracle fed the policy
    assert all(0.0 <= r <= 1.0 for r in rec["risk"])
    assert rec["token_stats"] == {"ticks": rec["ticks"]}


def test_token_stats_count_the_episode_not_what_the_worker_ran_before():
    # The oracle's counter runs since construction; a record holds this episode's share only,
    # so records do not depend on how episodes were spread over worker processes.
    agent = SwappedTokenAgentFactory(TokenAgentFactory(), "oracle").build()
    first, second = (run_episode(agent, ROUTE, s, CONFIG) for s in (0, 1))
    assert first["token_stats"] == {"ticks": first["ticks"]}
    assert second["token_stats"] == {"ticks": second["ticks"]}
    assert agent.token.stats == {"ticks": first["ticks"] + second["ticks"]}


def test_swapped_placebo_agent_replays_by_episode_seed(tmp_path):
    path = tmp_path / "traces.json"
    s0, s1 = episode_seed(ROUTE.seed, 0), episode_seed(ROUTE.seed, 1)
    path.write_text(json.dumps({str(s0): [0.25] * 5, str(s1): [0.75, 0.5]}))
    agent = SwappedTokenAgentFactory(TokenAgentFactory(), "placebo", str(path)).build()
    a = run_episode(agent, ROUTE, 0, CONFIG)
    b = run_episode(agent, ROUTE, 1, CONFIG)
    assert a["risk"] == [0.25] * a["ticks"]
    assert b["risk"] == [0.75] + [0.5] * (b["ticks"] - 1)
    with pytest.raises(ValueError, match="needs traces"):
        SwappedTokenAgentFactory(TokenAgentFactory(), "placebo")
