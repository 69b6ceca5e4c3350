"""Whole episodes from a clip manifest, scored causally as RiskToken scores them.

highway-Collide cuts several overlapping clips out of each episode (a collision's base cut and
its re-cuts, an expert drive's windows); each record knows where it starts in its episode
(``meta["episode_start_frame"]``). `stitch_episodes` puts the clips of one episode back together
into contiguous stretches, so a scorer can run over the longest history the data holds instead of
one 10 s clip. Records without that metadata are episodes of their own.

`embed_episodes` runs the frozen backbone once per frame on the causal window ending there
(`vlaad_plugin.windows.causal_window`: the warm-up pads with the stretch's first frame), each
frame preprocessed once — the values `RiskToken(scorer, frame_stride=s)` returns on its frame
ticks. The embeddings are cached on disk (keyed like the clip cache), so every trained head of a
run is evaluated on them with its small head only.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save

from vlaad_plugin._io import atomic_write_bytes
from vlaad_plugin.data import load_clip
from vlaad_plugin.training import metrics as M
from vlaad_plugin.training.anticipation import WindowSet
from vlaad_plugin.training.cache import LoadedManifest, backbone_hash, manifest_hash
from vlaad_plugin.training.streaming import RiskTrace

__all__ = [
    "Episode",
    "EpisodeEmbeddings",
    "stitch_episodes",
    "load_episode_frames",
    "episode_oracle",
    "episode_camera",
    "episode_trace",
    "causal_window_index",
    "embed_episodes",
    "episode_traces",
    "episode_windows",
]

CAUSAL_FORMAT = "vlaad-causal-cache-v1"


@dataclass(frozen=True)
class Episode:
    """A contiguous stretch of one driven episode, assembled from its clips.

    Attributes:
        episode_id: ``<episode base>@<first frame>``.
        split: the clips' split.
        scenario: scenario type (``highway``, ``merge``, ...).
        agent: who drove.
        fps: frame rate.
        start: the stretch's first frame in the episode.
        length: frames in the stretch.
        collision_frame: the collision's frame index in the stretch (it may lie past the end),
            None for a collision-free episode.
        parts: ``(record, offset)`` pairs: each clip and where its first frame sits in the stretch.
        camera: the render that filmed it (`episode_camera`): ``"sim"``, or ``"stock HxW"`` for
            highway-env's stock viewer at that screen size (a ``--camera stock|mixed`` collection).
    """

    episode_id: str
    split: str
    scenario: str
    agent: str
    fps: float
    start: int
    length: int
    collision_frame: int | None
    parts: tuple
    camera: str = "sim"


def episode_camera(rec) -> str:
    """The render of a clip, from the manifest's ``meta["camera"]``: ``"stock HxW"`` or ``"sim"``."""
    cam = (rec.meta or {}).get("camera") or {}
    if cam.get("family") == "stock":
        return f"stock {cam.get('screen_height')}x{cam.get('screen_width')}"
    return "sim"


def episode_trace(ep: Episode, risk) -> RiskTrace:
    """``risk`` (one value per frame of ``ep``) as a `RiskTrace` carrying the episode's scenario,
    agent, split and camera (the groups of `streaming.streaming_report`)."""
    meta = {"split": ep.split, "camera": ep.camera}
    return RiskTrace(ep.episode_id, risk, ep.fps, ep.collision_frame, ep.scenario, ep.agent, meta)


def _episode_key(rec) -> tuple[str, int]:
    """(episode base name, episode frame of the clip's first frame)."""
    start = rec.meta.get("episode_start_frame") if rec.meta else None
    if isinstance(start, int) and rec.parent_id and rec.num_frames:
        return rec.parent_id.rsplit("-", 1)[0], start  # "<base>-c0" / "<base>-n" -> "<base>"
    return rec.clip_id, 0


def _scenario_type(rec) -> str:
    if rec.infraction and rec.infraction.get("scenario_type"):
        return str(rec.infraction["scenario_type"])
    return (rec.scenario or "?").split("/")[0]


def stitch_episodes(records: Sequence) -> list[Episode]:
    """Group clips by episode and merge overlapping or touching clips into stretches.

    A stretch that starts after its episode's collision holds no pre-impact frame and is left
    out. Order: by first appearance in ``records``, then by start frame.
    """
    groups: dict[tuple[str, str], list[tuple[int, object]]] = {}
    for rec in records:
        base, start = _episode_key(rec)
        groups.setdefault((rec.split, base), []).append((start, rec))
    out: list[Episode] = []
    for (split, base), members in groups.items():
        members.sort(key=lambda m: (m[0], m[1].clip_id))
        hits = {s + r.collision_frame for s, r in members if r.collision_frame is not None}
        if len(hits) > 1:
            raise ValueError(
                f"episode {base!r}: its clips disagree on the collision frame ({sorted(hits)})"
            )
        collision = hits.pop() if hits else None
        stretches: list[list[tuple[int, object]]] = []
        end = 0
        for start, rec in members:
            length = int(rec.num_frames or 1)
            if stretches and start <= end:  # overlapping or touching: the same stretch
                stretches[-1].append((start, rec))
                end = max(end, start + length)
            else:
                stretches.append([(start, rec)])
                end = start + length
        for stretch in stretches:
            first = stretch[0][0]
            last = max(s + int(r.num_frames or 1) for s, r in stretch)
            if collision is not None and collision < first:
                continue
            rec0 = stretch[0][1]
            out.append(
                Episode(
                    episode_id=f"{base}@{first}",
                    split=split,
                    scenario=_scenario_type(rec0),
                    agent=str(rec0.agent or "?"),
                    fps=float(rec0.fps or 4.0),
                    start=first,
                    length=last - first,
                    collision_frame=None if collision is None else collision - first,
                    parts=tuple((r, s - first) for s, r in stretch),
                    camera=episode_camera(rec0),
                )
            )
    return out


def load_episode_frames(
    episode: Episode, root: str | os.PathLike, loader: Callable | None = None
) -> np.ndarray:
    """The stretch's frames ``(length, H, W, 3)`` uint8, filled from its clips."""
    loader = loader or load_clip
    if len(episode.parts) == 1:  # one clip (its length may be unknown to the manifest)
        return loader(episode.parts[0][0], Path(root))
    frames = None
    for rec, offset in episode.parts:
        clip = loader(rec, Path(root))  # (L, H, W, 3)
        if frames is None:
            frames = np.zeros((episode.length, *clip.shape[1:]), dtype=clip.dtype)
        frames[offset : offset + len(clip)] = clip[: episode.length - offset]
    return frames


def episode_oracle(episode: Episode) -> np.ndarray | None:
    """The stretch's per-frame oracle risk ``(length,)`` from its clips' ``meta["oracle_risk"]``
    (collected with ``record_oracle``), or None when any clip lacks it."""
    if not episode.parts:
        return None
    out = np.zeros(episode.length, dtype=np.float32)
    for rec, offset in episode.parts:
        risk = (rec.meta or {}).get("oracle_risk")
        if not isinstance(risk, list):
            return None
        out[offset : offset + len(risk)] = np.asarray(risk, np.float32)[: episode.length - offset]
    return out


def causal_window_index(length: int, num_frames: int) -> np.ndarray:
    """``(length, K)`` frame indices of the causal window ending at each frame (warm-up: the
    first frame repeated), the rule of `vlaad_plugin.windows.causal_window`."""
    ends = np.arange(length)[:, None]
    return (ends - num_frames + 1 + np.arange(num_frames)[None, :]).clip(min=0)


@dataclass
class EpisodeEmbeddings:
    """Per-frame causal-window embeddings of a list of episodes.

    Attributes:
        episodes: the stretches, in order.
        embeds: ``(F, P)`` all frames' window embeddings, episode after episode.
        offsets: ``(E + 1,)`` episode i owns rows ``offsets[i]:offsets[i+1]``.
        hit: loaded from the cache file.
        path: the cache file (None when not cached).
    """

    episodes: list[Episode]
    embeds: torch.Tensor
    offsets: torch.Tensor
    hit: bool = False
    path: Path | None = None

    def of(self, i: int) -> torch.Tensor:
        """``(length_i, P)`` the window embeddings of episode ``i``."""
        return self.embeds[self.offsets[i] : self.offsets[i + 1]]


def _embed_one(scorer, frames: np.ndarray, batch: int) -> torch.Tensor:
    k = scorer.config.num_frames
    with torch.inference_mode():
        pixels = scorer.pixel_values(torch.from_numpy(np.ascontiguousarray(frames)))  # (n, 3, S, S)
        index = torch.from_numpy(causal_window_index(len(frames), k))  # (n, K)
        out = [
            scorer.encode_pixels(pixels[index[s : s + batch]]).float()  # (b, P)
            for s in range(0, len(frames), batch)
        ]
    return torch.cat(out)


def embed_episodes(
    scorer,
    manifest: LoadedManifest,
    episodes: Sequence[Episode],
    cache_dir: str | os.PathLike | None,
    *,
    batch_size: int = 32,
    progress: bool = False,
    loader: Callable | None = None,
) -> EpisodeEmbeddings:
    """Causal-window embeddings of every frame of ``episodes`` (cached under ``cache_dir``)."""
    episodes = list(episodes)
    ids = [e.episode_id for e in episodes]
    path = key = None
    if cache_dir is not None:
        key_parts = {
            "format": CAUSAL_FORMAT,
            "manifest": manifest_hash(manifest),
            "backbone": backbone_hash(scorer),
            "num_frames": scorer.config.num_frames,
            "episodes": hashlib.sha256(json.dumps(ids).encode()).hexdigest(),
        }
        key = hashlib.sha256(json.dumps(key_parts, sort_keys=True).encode()).hexdigest()
        path = Path(cache_dir) / f"causal-{key[:24]}.safetensors"
    if path is not None and path.is_file():
        try:
            tensors = load_file(str(path))
            return EpisodeEmbeddings(
                episodes, tensors["embeds"], tensors["offsets"], hit=True, path=path
            )
        except (OSError, ValueError, KeyError):
            pass  # unreadable: recompute
    bar = None
    if progress:
        from tqdm.auto import tqdm  # optional progress bar, as in the clip cache

        bar = tqdm(total=len(episodes), desc="embedding episodes", unit="episode", leave=False)
    was_training = scorer.training
    scorer.eval()
    chunks, offsets = [], [0]
    try:
        for ep in episodes:
            frames = load_episode_frames(ep, manifest.root, loader)
            chunks.append(_embed_one(scorer, frames, batch_size))
            offsets.append(offsets[-1] + len(frames))
            if bar is not None:
                bar.update(1)
    finally:
        scorer.train(was_training)
        if bar is not None:
            bar.close()
    p = scorer.config.video_dim
    embeds = torch.cat(chunks) if chunks else torch.zeros(0, p)
    result = EpisodeEmbeddings(episodes, embeds, torch.tensor(offsets), path=path)
    if path is not None:
        data = save(
            {"embeds": embeds.contiguous(), "offsets": result.offsets},
            metadata={"format": CAUSAL_FORMAT, "key": key, "episodes": json.dumps(ids)},
        )
        atomic_write_bytes(path, data)
    return result


def episode_traces(head, emb: EpisodeEmbeddings, select: Sequence[int] | None = None):
    """`RiskTrace` per episode (frame rate) of a head on the cached window embeddings."""
    traces = []
    idx = range(len(emb.episodes)) if select is None else select
    with torch.no_grad():
        for i in idx:
            ep = emb.episodes[i]
            logits = head.head(emb.of(i))[1].double().numpy()  # (length,)
            traces.append(episode_trace(ep, M.sigmoid(logits)))
    return traces


def episode_windows(
    emb: EpisodeEmbeddings,
    select: Sequence[int],
    num_frames: int,
    captions: torch.Tensor | None,
    caption_ids: torch.Tensor,
    stride: int = 1,
) -> WindowSet:
    """Full causal windows (no warm-up) of episodes ``select`` as a `WindowSet` for training.

    Args:
        captions / caption_ids: one row per selected episode (e.g. its collision clip's caption).
        stride: keep every ``stride``-th window.
    """
    embeds, stream, ends, collision, fps = [], [], [], [], []
    for j, i in enumerate(select):
        ep = emb.episodes[i]
        e = np.arange(num_frames - 1, emb.of(i).shape[0], stride)
        embeds.append(emb.of(i)[torch.as_tensor(e)])
        stream.append(np.full(e.size, j))
        ends.append(e)
        collision.append(ep.collision_frame)
        fps.append(ep.fps)
    return WindowSet.from_lists(embeds, stream, ends, collision, fps, captions, caption_ids)
