"""Captions: collision captions from the infraction log, normal captions from per-frame scene facts.

Normal clips follow the paper's two-stage summarisation: each frame's facts (lane, speed,
neighbours, manoeuvre) become a one-line frame summary, and the frame summaries of a clip are
summarised into one clip caption. The default summariser is deterministic templates; collision
and normal captions share openings, speed and traffic phrases and vary their order and wording,
so the label cannot be read off the sentence shape alone (the event itself is, of course, named).

Optionally a local LLM served by Ollama on localhost does both stages with the paper's prompts
(`SUMMARISE_PROMPT`, `PARAPHRASE_PROMPT`), sampling one of two models with p = 0.5 per call; when
no server answers, captioning falls back to the templates with one warning.
"""

from __future__ import annotations

import json
import math
import urllib.error
import urllib.request
import warnings
from collections.abc import Sequence

import numpy as np

from vlaad_plugin.sim.actors import Pedestrian

__all__ = [
    "SUMMARISE_PROMPT",
    "PARAPHRASE_PROMPT",
    "DEFAULT_OLLAMA_MODELS",
    "frame_facts",
    "frame_summary",
    "normal_caption",
    "collision_caption",
    "OllamaClient",
    "Captioner",
]

SUMMARISE_PROMPT = (
    "Summarize the following text:\n{input_text}\n"
    "Only output the summarized message with nothing before it."
)
PARAPHRASE_PROMPT = (
    "Paraphrase the following text while keeping the original meaning:\n{input_text}\n"
    "Only output the paraphrased message with nothing before it. "
    "The word drive must be in your response."
)
DEFAULT_OLLAMA_MODELS = ("llama3.2:3b", "gemma2:2b")

_ROAD = {
    "motorway": [
        "on a {lanes}-lane motorway",
        "along a {lanes}-lane highway",
        "on a busy {lanes}-lane freeway",
    ],
    "motorway on-ramp": [
        "on a motorway next to an on-ramp",
        "near a merging ramp on the highway",
        "where an on-ramp joins the motorway",
    ],
    "roundabout": [
        "through a two-lane roundabout",
        "around a roundabout",
        "into a busy roundabout",
    ],
    "intersection": [
        "through an unsignalised four-way intersection",
        "across a crossroads",
        "at a four-way junction",
    ],
    "road": ["on the road"],
}
_SUBJECT = ["The ego car", "The ego vehicle", "Our car", "The car"]
_DRIVE = ["drives", "travels", "moves", "is driving"]
_NUM = {2: "two", 3: "three", 4: "four", 5: "five"}


def _kmh(v: float) -> int:
    return int(round(max(0.0, v) * 3.6))


def frame_facts(env, agent: int = 0) -> dict:
    """Per-frame scene facts of a controlled vehicle (JSON-safe): the captioner's input."""
    u = env.unwrapped
    ego = u.controlled_vehicles[agent]
    road = u.road
    lane_index = tuple(ego.lane_index) if ego.lane_index else None
    lanes = len(road.network.graph[lane_index[0]][lane_index[1]]) if lane_index else 1
    near, peds, front = 0, 0, None
    c, s = math.cos(ego.heading), math.sin(ego.heading)
    for obj in list(road.vehicles) + list(road.objects):
        if obj is ego:
            continue
        d = obj.position - ego.position
        dist = float(math.hypot(d[0], d[1]))
        if isinstance(obj, Pedestrian):
            peds += dist < 30.0
            continue
        if dist < 30.0:
            near += 1
        ahead, lat = d[0] * c + d[1] * s, -d[0] * s + d[1] * c
        if 0 < ahead < 60 and abs(lat) < 2.0 and (front is None or ahead < front):
            front = float(ahead)
    return {
        "speed": round(float(ego.speed), 2),
        "heading": round(float(ego.heading), 4),
        "lane": list(lane_index) if lane_index else None,
        "lanes": int(lanes),
        "lane_id": int(lane_index[2]) if lane_index else 0,
        "near": int(near),
        "pedestrians": int(peds),
        "front_gap": None if front is None else round(front, 1),
    }


def _manoeuvres(facts: Sequence[dict]) -> list[str]:
    out = []
    if len(facts) < 2:
        return out
    speeds = np.array([f["speed"] for f in facts])
    roads = [tuple(f["lane"][:2]) if f["lane"] else None for f in facts]
    ids = [f["lane_id"] for f in facts]
    for a, b, ra, rb in zip(ids[:-1], ids[1:], roads[:-1], roads[1:], strict=True):
        if ra == rb and a != b:
            out.append("changes lane to the left" if b < a else "changes lane to the right")
            break
    heading = np.unwrap(np.array([f["heading"] for f in facts]))
    turn = float(heading[-1] - heading[0])
    if turn > 0.9:
        out.append("turns right")
    elif turn < -0.9:
        out.append("turns left")
    if speeds.min() < 1.0 and speeds.max() > 3.0:
        out.append("comes to a stop to yield")
    elif speeds[-1] < speeds[0] - 4:
        out.append("slows down")
    elif speeds[-1] > speeds[0] + 4:
        out.append("speeds up")
    return out


def frame_summary(f: dict, road_type: str) -> str:
    """Stage 1: one frame's facts as one line."""
    parts = [f"speed {_kmh(f['speed'])} km/h", f"lane {f['lane_id'] + 1} of {f['lanes']}"]
    parts.append(f"{f['near']} vehicles within 30 m")
    if f["front_gap"] is not None:
        parts.append(f"car ahead at {f['front_gap']:.0f} m")
    if f["pedestrians"]:
        parts.append(f"{f['pedestrians']} pedestrians nearby")
    return f"{road_type}: " + ", ".join(parts)


def _traffic(near: float, rng) -> str:
    if near >= 5:
        return str(
            rng.choice(
                ["in dense traffic", "surrounded by heavy traffic", "in a crowded stream of cars"]
            )
        )
    if near >= 2:
        return str(
            rng.choice(
                ["with moderate traffic around", "among a few other cars", "in medium traffic"]
            )
        )
    return str(
        rng.choice(
            ["on a fairly empty road", "with little traffic around", "with few other cars nearby"]
        )
    )


def _opening(facts: Sequence[dict], road_type: str, rng) -> tuple[str, str, str]:
    lanes = facts[0]["lanes"] if facts else 2
    road = str(rng.choice(_ROAD.get(road_type, _ROAD["road"]))).format(
        lanes=_NUM.get(lanes, str(lanes))
    )
    subject = str(rng.choice(_SUBJECT))
    verb = str(rng.choice(_DRIVE))
    return subject, verb, road


def _speed_phrase(facts: Sequence[dict], rng) -> str:
    v = [f["speed"] for f in facts] or [0.0]
    a, b = _kmh(v[0]), _kmh(v[-1])
    if abs(a - b) <= 8:
        return str(
            rng.choice(["at about {m} km/h", "at a steady {m} km/h", "at roughly {m} km/h"])
        ).format(m=_kmh(float(np.mean(v))))
    return str(
        rng.choice(["going from {a} to {b} km/h", "with its speed changing from {a} to {b} km/h"])
    ).format(a=a, b=b)


def normal_caption(facts: Sequence[dict], road_type: str, rng: np.random.Generator) -> str:
    """Stage 2 (templates): the clip's frame facts summarised into one caption."""
    subject, verb, road = _opening(facts, road_type, rng)
    near = float(np.mean([f["near"] for f in facts])) if facts else 0.0
    man = _manoeuvres(facts)
    clauses = [_speed_phrase(facts, rng), _traffic(near, rng)]
    rng.shuffle(clauses)
    text = f"{subject} {verb} {road} {clauses[0]}, {clauses[1]}"
    if man:
        text += f", and {' and '.join(man)}"
    gaps = [f["front_gap"] for f in facts if f["front_gap"] is not None]
    if gaps and rng.random() < 0.6:
        text += str(
            rng.choice(
                [". It follows a car about {g} m ahead", ". A car drives about {g} m in front"]
            )
        ).format(g=int(np.median(gaps)))
    peds = max((f["pedestrians"] for f in facts), default=0)
    if peds and rng.random() < 0.8:
        text += str(
            rng.choice(
                [". Pedestrians cross the road nearby", ". People walk across the street nearby"]
            )
        )
    return text + "."


def _where(rel: Sequence[float] | None) -> str:
    if rel is None:
        return ""
    x, y = rel
    if abs(x) >= abs(y):
        return "ahead of it" if x > 0 else "behind it"
    return "on its left" if y > 0 else "on its right"


def collision_caption(
    infraction: dict, facts: Sequence[dict], road_type: str, rng: np.random.Generator
) -> str:
    """A collision clip's caption from its infraction log entry and the frames before it."""
    subject, verb, road = _opening(facts, road_type, rng)
    near = float(np.mean([f["near"] for f in facts])) if facts else 0.0
    clauses = [_speed_phrase(facts, rng), _traffic(near, rng)]
    rng.shuffle(clauses)
    hit = str(rng.choice(["collides with", "crashes into", "hits", "runs into", "strikes"]))
    kind = infraction["type"]
    v_e, v_o = _kmh(infraction.get("ego_speed", 0.0)), _kmh(infraction.get("other_speed", 0.0))
    if kind == "vehicle":
        where = _where(infraction.get("rel_position"))
        rear = where == "behind it"
        other = "a car" if not rear else "a car coming from behind"
        event = (
            f"{hit} {other} {where}".strip()
            if not rear
            else str(
                rng.choice(["is struck by a car from behind", "gets rear-ended by a following car"])
            )
        )
        detail = f" at {v_e} km/h while the other car moves at {v_o} km/h"
    elif kind == "pedestrian":
        event = f"{hit} a pedestrian crossing the road"
        detail = f" at {v_e} km/h"
    elif kind == "layout":
        obj = str(
            rng.choice(
                [
                    "a stalled obstacle blocking the lane",
                    "a static obstacle on the road",
                    "the barrier at the end of the lane",
                ]
            )
        )
        event = f"{hit} {obj}"
        detail = f" at {v_e} km/h"
    else:
        event = str(
            rng.choice(
                [
                    "drifts off the road and hits the roadside",
                    "leaves the carriageway and strikes the kerb",
                ]
            )
        )
        detail = f" at {v_e} km/h"
    man = _manoeuvres(facts)
    lead = f"{subject} {verb} {road} {clauses[0]}, {clauses[1]}"
    if man:
        lead += f", {man[0]}"
    return f"{lead}, then {event}{detail}."


class OllamaClient:
    """Minimal client of a local Ollama server (``POST /api/generate``, no streaming).

    Args:
        url: server root; only loopback hosts are accepted (captions never leave the machine).
        models: the two models sampled with p = 0.5 per call (the paper's).
        timeout_s: per-request timeout.
    """

    def __init__(
        self,
        url: str = "http://127.0.0.1:11434",
        models: Sequence[str] = DEFAULT_OLLAMA_MODELS,
        timeout_s: float = 30.0,
    ) -> None:
        from urllib.parse import urlparse

        host = urlparse(url).hostname
        if host not in ("127.0.0.1", "localhost", "::1"):
            raise ValueError(
                f"ollama url: expected a localhost server, got host {host!r} in {url!r}"
            )
        if not models:
            raise ValueError("models: expected at least one Ollama model name, got none")
        self.url = url.rstrip("/")
        self.models = tuple(models)
        self.timeout_s = float(timeout_s)

    def generate(self, model: str, prompt: str, *, seed: int = 0) -> str:
        """One completion; raises OSError/ValueError when the server fails or answers oddly."""
        body = json.dumps(
            {
                "model": model,
                "prompt": prompt,
                "stream": False,
                "options": {"seed": int(seed), "temperature": 0.7},
            }
        ).encode()
        req = urllib.request.Request(
            f"{self.url}/api/generate", data=body, headers={"Content-Type": "application/json"}
        )
        with urllib.request.urlopen(req, timeout=self.timeout_s) as resp:  # noqa: S310 (loopback only)
            payload = json.loads(resp.read().decode("utf-8"))
        text = payload.get("response") if isinstance(payload, dict) else None
        if not isinstance(text, str) or not text.strip():
            raise ValueError(
                f"ollama: expected a JSON object with a non-empty 'response', got {str(payload)[:120]!r}"
            )
        return text.strip()

    def summarise(self, text: str, rng: np.random.Generator) -> str:
        model = self.models[int(rng.integers(len(self.models)))]
        return self.generate(
            model, SUMMARISE_PROMPT.format(input_text=text), seed=int(rng.integers(2**31))
        )

    def paraphrase(self, text: str, rng: np.random.Generator) -> str:
        model = self.models[int(rng.integers(len(self.models)))]
        out = self.generate(
            model, PARAPHRASE_PROMPT.format(input_text=text), seed=int(rng.integers(2**31))
        )
        if "drive" not in out.lower():
            raise ValueError("ollama paraphrase lacks the required word 'drive'")
        return out


class Captioner:
    """Templates by default; an `OllamaClient` on top when given (falls back with one warning)."""

    def __init__(self, ollama: OllamaClient | None = None) -> None:
        self.ollama = ollama
        self.llm_failed = False
        self.llm_captions = 0

    def _llm(self, source_text: str, fallback: str, rng) -> str:
        if self.ollama is None or self.llm_failed:
            return fallback
        try:
            summary = self.ollama.summarise(source_text, rng)
            try:
                out = self.ollama.paraphrase(summary, rng)
            except ValueError:
                out = summary
            self.llm_captions += 1
            return out
        except (OSError, ValueError, urllib.error.URLError) as exc:
            self.llm_failed = True
            warnings.warn(
                f"Ollama captioning unavailable ({exc}); falling back to templates", stacklevel=2
            )
            return fallback

    def normal(self, facts: Sequence[dict], road_type: str, rng) -> str:
        text = normal_caption(facts, road_type, rng)
        if self.ollama is None or self.llm_failed:
            return text
        frames = "\n".join(frame_summary(f, road_type) for f in facts)
        return self._llm(frames, text, rng)

    def collision(self, infraction: dict, facts: Sequence[dict], road_type: str, rng) -> str:
        text = collision_caption(infraction, facts, road_type, rng)
        if self.ollama is None or self.llm_failed:
            return text
        source = f"{infraction['message']}. Infraction type: {infraction['type']}. Scenario: {infraction['scenario']}. {text}"
        return self._llm(source, text, rng)
