"""Collection configuration and presets."""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any

from vlaad_plugin._checks import check_number
from vlaad_plugin.rates import DEFAULT_RATES, Rates
from vlaad_plugin.sim.cameras import CAMERAS, check_scaling_range
from vlaad_plugin.sim.clocks import check_simulation_hz
from vlaad_plugin.sim.oracle import OracleConfig, oracle_pairs
from vlaad_plugin.sim.scenarios import SCENARIOS
from vlaad_plugin.strict import StrictConfig, check_bool, check_choice, check_int

__all__ = ["CollectConfig", "PRESETS", "preset"]

_FAILING_AGENTS = ("degraded", "expert")
_TUPLE_FIELDS = (
    "scenarios",
    "train_variants",
    "val_variants",
    "base_range_s",
    "aug_range",
    "ollama_models",
    "multi_agent_scenarios",
    "test_variants",
    "camera_scaling_range",
)
# written by `to_dict` only when not at their defaults: a default collection's config, card and
# resume check stay as before the camera and oracle options existed
_OPTIONAL_FIELDS = (
    "camera",
    "camera_scaling_range",
    "camera_centering_jitter",
    "record_oracle",
    "oracle",
    "failing_agent_checkpoint",
)
_INT_BOUNDS = (
    ("failure_episodes", 0, 100_000),
    ("val_failure_episodes", 0, 100_000),
    ("normal_episodes", 0, 100_000),
    ("val_normal_episodes", 0, 100_000),
    ("normal_stride_frames", 1, 10_000),
    ("normal_clips_per_episode", 0, 10_000),
    ("clip_frames", 2, 10_000),
    ("control_hz", 1, 200),
    ("simulation_hz", 1, 200),
    ("frame_size", 16, 1024),
    ("augment", 0, 100),
    ("seed", 0, 2**31 - 1),
    ("multi_agent_episodes", 0, 100_000),
    ("val_multi_agent_episodes", 0, 100_000),
    ("multi_agents", 2, 8),
    ("test_failure_episodes", 0, 100_000),
    ("test_normal_episodes", 0, 100_000),
    ("failing_normal_clips", 0, 10_000),
)
_MULTI_AGENT_SCENARIOS = (
    "highway",
    "highway-blocked",
    "intersection",
)  # honour controlled_vehicles


@dataclass(frozen=True)
class CollectConfig(StrictConfig):
    """Everything that determines a collected dataset (same config -> identical dataset).

    Attributes:
        name: preset name (recorded in the card).
        scenarios: `vlaad_plugin.sim.SCENARIOS` keys.
        train_variants / val_variants: scenario variants of each split; disjoint, so validation
            configurations never appear in training (the Town 12 / Town 13 analogue).
        failure_episodes / val_failure_episodes: failing-agent episodes per configuration.
        normal_episodes / val_normal_episodes: expert episodes per configuration.
        failure_max_s: a failing episode without a collision by then is dropped [s].
        normal_episode_s: length of an expert episode [s].
        normal_stride_frames / normal_clips_per_episode: normal windows every this many frames,
            at most this many per episode.
        clip_frames: frames per clip (40 = 10 s at 4 Hz).
        frame_hz / control_hz: the dataset's frame and control clocks (`rates`; default
            `DEFAULT_RATES`); simulation_hz: highway-env's physics clock.
        frame_size: frame side in pixels.
        augment: re-cuts per collision with the collision at a uniform position in
            ``aug_range`` (fractions of the clip); the base cut uses ``base_range_s`` (seconds).
        failing_agent: ``"degraded"`` (`DegradedExpert`), ``"expert"``, or ``"module:factory"``
            where ``factory(seed=...)`` returns any ``agent(env) -> action`` callable (the
            TF++-style policy plugs in here).
        failing_agent_checkpoint: a checkpoint directory handed to a ``"module:factory"``
            failing agent as ``factory(seed=..., checkpoint=DIR)``; with
            ``vlaad_plugin.recipes.tfpp.agent:collection_driver`` a saved TF++-style policy
            drives, so a scorer trained on the collection sees that policy's own crashes.
            Empty (default): ``factory(seed=...)``.
        frame_format: ``".avi"`` (lossless PNG-in-AVI, default), ``".mkv"`` or ``""`` (PNG folder).
        seed: base seed of all episode seeds.
        captions: ``"template"`` or ``"ollama"`` (local server; falls back to templates).
        ollama_url / ollama_models: the Ollama server and the two models sampled with p = 0.5.
        multi_agent_episodes / val_multi_agent_episodes: episodes per configuration of
            ``multi_agent_scenarios`` with ``multi_agents`` failing drivers, run through the
            PettingZoo wrapper (`vlaad_plugin.adapters.pettingzoo`); each vehicle gets its own
            clip stream (frames centred on it, its own infractions). Custom failing agents must
            then accept ``act(env, agent_index)``.
        test_variants / test_failure_episodes / test_normal_episodes: a test split (none by
            default): scenario variants disjoint from training (they may be the validation
            variants: the seeds never overlap), for thresholds picked on val and numbers
            reported on test.
        failing_normal_clips: normal clips per failing-agent episode, cut from its
            collision-free stretch (ending >= 2 s before a collision); 0 (default): normal
            clips come from the expert only, and the driving agent predicts the label.
        camera: what films each episode (`vlaad_plugin.sim.cameras`): ``"sim"`` (default: the
            project's ``frame_size`` square top-down render), ``"stock"`` (highway-env's own
            viewer with the stock screen size, scaling and centering of the matching env:
            highway-fast / merge 150×600, roundabout / intersection 600×600) or ``"mixed"``
            (both: every episode gives its clips once per camera). Stock clips get ``-stock``
            in their ids, ``source`` ``highway-env-stock`` and the camera in ``meta["camera"]``.
        camera_scaling_range: stock cameras scale by the stock scaling times a factor drawn
            log-uniformly per episode from this range (``(1, 1)``: stock exactly).
        camera_centering_jitter: stock cameras move each centering coordinate by up to this
            much (uniform, per episode).
        record_oracle: also record, per clip frame, the privileged oracle risk of the filmed
            vehicle (`vlaad_plugin.sim.oracle.oracle_risk`, read off the simulator's state at
            that frame) in ``meta["oracle_risk"]``: the dense target of the ``"oracle"``
            backbone objective and the oracle reference row of the streaming metrics. Off by
            default (a default collection stays byte-identical).
        oracle: which oracle ``record_oracle`` records, as an `oracle_pairs` spec (e.g.
            ``"model:brake,horizon_s:6,actors:route"``), or several joined by ``+`` to record
            the mean of their risks; ``""``: ``OracleConfig()``, the constant-velocity model.
            Each frame reads the state after that frame's tick, and the ego's controls are the
            ones it last applied: the ``takeover`` model (it needs a driver) and ``proposal``
            (there is no proposed action) are refused.
    """

    name: str = "custom"
    scenarios: tuple[str, ...] = (
        "highway",
        "highway-blocked",
        "merge",
        "roundabout",
        "intersection",
    )
    train_variants: tuple[int, ...] = (0, 1, 2)
    val_variants: tuple[int, ...] = (3,)
    failure_episodes: int = 2
    val_failure_episodes: int = 2
    normal_episodes: int = 1
    val_normal_episodes: int = 1
    failure_max_s: float = 30.0
    normal_episode_s: float = 20.0
    normal_stride_frames: int = 20
    normal_clips_per_episode: int = 3
    clip_frames: int = 40
    frame_hz: float = DEFAULT_RATES.frame_hz
    control_hz: int = int(DEFAULT_RATES.control_hz)
    simulation_hz: int = int(DEFAULT_RATES.control_hz)
    frame_size: int = 128
    augment: int = 5
    base_range_s: tuple[float, float] = (2.5, 7.5)
    aug_range: tuple[float, float] = (0.1, 0.9)
    failing_agent: str = "degraded"
    frame_format: str = ".avi"
    seed: int = 0
    captions: str = "template"
    ollama_url: str = "http://127.0.0.1:11434"
    ollama_models: tuple[str, ...] = ("llama3.2:3b", "gemma2:2b")
    multi_agent_episodes: int = 0
    val_multi_agent_episodes: int = 0
    multi_agents: int = 2
    multi_agent_scenarios: tuple[str, ...] = ("highway", "intersection")
    test_variants: tuple[int, ...] = ()
    test_failure_episodes: int = 0
    test_normal_episodes: int = 0
    failing_normal_clips: int = 0
    camera: str = "sim"
    camera_scaling_range: tuple[float, float] = (1.0, 1.0)
    camera_centering_jitter: float = 0.0
    record_oracle: bool = False
    oracle: str = ""
    failing_agent_checkpoint: str = ""

    def __post_init__(self) -> None:
        for name in _TUPLE_FIELDS:  # from_dict / JSON give lists
            value = getattr(self, name)
            if isinstance(value, list):
                object.__setattr__(self, name, tuple(value))
        self._check_scenarios()
        for name, lo, hi in _INT_BOUNDS:
            check_int(self, name, minimum=lo, maximum=hi)
        for name in ("failure_max_s", "normal_episode_s", "frame_hz"):
            check_number(self, name, minimum=0.0, inclusive=False)
        self._check_clip_timing()
        if self.failing_agent not in _FAILING_AGENTS and ":" not in self.failing_agent:
            raise ValueError(
                f"CollectConfig.failing_agent: expected one of {_FAILING_AGENTS} or "
                f"'module:factory', got {self.failing_agent!r}"
            )
        if not isinstance(self.failing_agent_checkpoint, str):
            raise TypeError(
                "CollectConfig.failing_agent_checkpoint: expected a directory path (str), got "
                f"{type(self.failing_agent_checkpoint).__name__}"
            )
        if self.failing_agent_checkpoint and ":" not in self.failing_agent:
            raise ValueError(
                "CollectConfig.failing_agent_checkpoint: only a 'module:factory' failing agent "
                f"takes a checkpoint, got failing_agent {self.failing_agent!r}"
            )
        check_choice(self, "frame_format", (".avi", ".mkv", ""))  # "": a PNG folder
        bad = [m for m in self.multi_agent_scenarios if m not in _MULTI_AGENT_SCENARIOS]
        if bad:
            raise ValueError(
                f"CollectConfig.multi_agent_scenarios: expected names from "
                f"{_MULTI_AGENT_SCENARIOS}, got {bad}"
            )
        check_choice(self, "captions", ("template", "ollama"))
        check_bool(self, "record_oracle")
        self.oracle_configs()  # validates `oracle`
        self._check_camera()
        # The clocks must fit together (checked again by make_env, but fail before any work).
        check_simulation_hz(self.rates, self.simulation_hz)

    def oracle_configs(self) -> tuple[OracleConfig, ...]:
        """The oracle configs whose mean risk ``record_oracle`` records (from ``oracle``)."""
        if not isinstance(self.oracle, str):
            raise TypeError(
                f"CollectConfig.oracle: expected an oracle spec (str), got "
                f"{type(self.oracle).__name__}"
            )
        if self.oracle and not self.record_oracle:
            raise ValueError(
                f"CollectConfig.oracle: names the recorded oracle, but record_oracle is off; got "
                f"oracle={self.oracle!r} (use --record-oracle {self.oracle})"
            )
        if not self.oracle:
            return (OracleConfig(),)
        configs = tuple(OracleConfig(**dict(oracle_pairs(part))) for part in self.oracle.split("+"))
        if any(c.model == "takeover" or c.proposal for c in configs):
            raise ValueError(
                f"CollectConfig.oracle: a collection records the oracle of the state alone; the "
                f"takeover model (it needs a driver) and proposal:true (no proposed action) are "
                f"refused, got {self.oracle!r}"
            )
        return configs

    def _check_scenarios(self) -> None:
        bad = [s for s in self.scenarios if s not in SCENARIOS]
        if not self.scenarios or bad:
            raise ValueError(
                f"CollectConfig.scenarios: expected names from {sorted(SCENARIOS)}, "
                f"got {list(self.scenarios)}"
            )
        overlap = set(self.train_variants) & set(self.val_variants)
        if overlap:
            raise ValueError(
                f"CollectConfig: train_variants and val_variants must be disjoint (validation "
                f"configurations never appear in training), got both containing {sorted(overlap)}"
            )
        overlap = set(self.train_variants) & set(self.test_variants)
        if overlap:
            raise ValueError(
                f"CollectConfig: train_variants and test_variants must be disjoint, got both "
                f"containing {sorted(overlap)}"
            )
        for s in self.scenarios:
            n = len(SCENARIOS[s].variants)
            for v in (*self.train_variants, *self.val_variants, *self.test_variants):
                if not (isinstance(v, int) and 0 <= v < n):
                    raise ValueError(
                        f"CollectConfig variants: expected ints in [0, {n - 1}] for {s!r}, "
                        f"got {v!r}"
                    )

    def _check_camera(self) -> None:
        check_choice(self, "camera", CAMERAS)
        check_scaling_range(self, "camera_scaling_range")
        check_number(self, "camera_centering_jitter", minimum=0.0, maximum=0.4)

    def to_dict(self) -> dict[str, Any]:
        """Every field as JSON types; the camera and oracle fields only when not at their defaults."""
        d = super().to_dict()
        for f in fields(self):
            if f.name in _OPTIONAL_FIELDS and getattr(self, f.name) == f.default:
                del d[f.name]
        return d

    def _check_clip_timing(self) -> None:
        if self.normal_episode_s * self.frame_hz < self.clip_frames:
            raise ValueError(
                f"CollectConfig.normal_episode_s: expected >= clip_frames / frame_hz = "
                f"{self.clip_frames / self.frame_hz} s (one clip), got {self.normal_episode_s}"
            )
        lo, hi = self.base_range_s
        if not 0 <= lo <= hi <= self.clip_frames / self.frame_hz:
            raise ValueError(
                "CollectConfig.base_range_s: expected 0 <= lo <= hi <= clip length in s, "
                f"got {self.base_range_s}"
            )
        lo, hi = self.aug_range
        if not 0 <= lo <= hi <= 1:
            raise ValueError(
                f"CollectConfig.aug_range: expected 0 <= lo <= hi <= 1, got {self.aug_range}"
            )

    @property
    def rates(self) -> Rates:
        """The control and frame clocks (validated: ``frame_hz`` must divide ``control_hz``)."""
        return Rates(control_hz=self.control_hz, frame_hz=self.frame_hz)


PRESETS: dict[str, CollectConfig] = {
    # ~1 minute on 2 cores: tiny frames, two scenarios, short episodes; for tests and CI.
    "smoke": CollectConfig(
        name="smoke",
        scenarios=("highway-blocked", "intersection"),
        train_variants=(0,),
        val_variants=(3,),
        failure_episodes=2,
        val_failure_episodes=1,
        normal_episodes=1,
        val_normal_episodes=1,
        failure_max_s=12.0,
        normal_episode_s=10.0,
        normal_stride_frames=20,
        normal_clips_per_episode=1,
        clip_frames=20,
        control_hz=4,
        simulation_hz=8,
        frame_size=64,
        augment=2,
        base_range_s=(1.0, 3.75),
    ),
    # <= ~5 minutes on 2 cores: all scenarios, a few hundred clips, balanced, train + val.
    "quick": CollectConfig(
        name="quick",
        failure_episodes=2,
        val_failure_episodes=2,
        normal_episodes=2,
        val_normal_episodes=2,
        failure_max_s=25.0,
        normal_episode_s=25.0,
        normal_stride_frames=20,
        normal_clips_per_episode=4,
        # 4 Hz control / 8 Hz physics: frames look the same at 4 Hz and the sim costs ~2x less
        control_hz=4,
        simulation_hz=8,
    ),
    # between quick and full (~2x quick's episodes): a test split (variant 3, seeds disjoint
    # from val) for thresholds on val and numbers on test, and normal clips from the failing
    # agent's collision-free stretches (de-confounded; balance with `vlaad train
    # --balance-agents`).
    "medium": CollectConfig(
        name="medium",
        failure_episodes=3,
        val_failure_episodes=2,
        normal_episodes=2,
        val_normal_episodes=1,
        test_variants=(3,),
        test_failure_episodes=2,
        test_normal_episodes=1,
        failing_normal_clips=2,
        failure_max_s=25.0,
        normal_episode_s=25.0,
        normal_stride_frames=20,
        normal_clips_per_episode=4,
        control_hz=4,
        simulation_hz=8,
    ),
    # paper scale: thousands of collision clips, tens of thousands of normal clips.
    "full": CollectConfig(
        name="full",
        failure_episodes=400,
        val_failure_episodes=400,
        normal_episodes=400,
        val_normal_episodes=400,
        failure_max_s=40.0,
        normal_episode_s=60.0,
        normal_stride_frames=20,
        normal_clips_per_episode=10,
        control_hz=int(DEFAULT_RATES.control_hz),
        simulation_hz=int(DEFAULT_RATES.control_hz),
    ),
}
# medium with ~2x the collision events (933 clips, 109 events; 240 s on 2 idle cores) and the
# oracle risk recorded per frame (the "oracle" backbone objective's target).
PRESETS["large"] = PRESETS["medium"].replace(
    name="large",
    failure_episodes=7,
    val_failure_episodes=3,
    test_failure_episodes=4,
    record_oracle=True,
)

# A scorer for one policy: quick's scenarios and splits with every episode driven by the failing
# agent (no expert episodes; normal clips from its collision-free stretches) at a TF++-style
# policy's 20 Hz clocks, the oracle recorded. With `--failing-agent
# vlaad_plugin.recipes.tfpp.agent:collection_driver --failing-agent-checkpoint RUN/policies/
# pretrained` that policy's own crashes (TF++ quick's checkpoint: 105 episodes, 76 collisions,
# 550 clips in 847 s on 2 cores).
PRESETS["policy"] = PRESETS["quick"].replace(
    name="policy",
    control_hz=20,
    simulation_hz=20,
    failure_episodes=6,
    val_failure_episodes=3,
    normal_episodes=0,
    val_normal_episodes=0,
    failing_normal_clips=3,
    record_oracle=True,
)


def preset(name: str) -> CollectConfig:
    """A preset by name; a miss lists the valid names."""
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown preset {name!r}; expected one of {sorted(PRESETS)}") from None
