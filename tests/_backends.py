"""Test-only RiskToken backends and tiny policies shared by the adapter tests."""

import numpy as np

__all__ = ["MeanBackend", "tiny_driving_data", "tiny_lerobot_policy"]


class MeanBackend:
    """A cheap RiskToken backend (the token's buffering and streams are the real code)."""

    num_frames = 4

    def prepare(self, frames):
        return frames.reshape(len(frames), -1).mean(axis=1, keepdims=True) / 255.0  # (N, 1)

    def score(self, windows):  # (M, K, 1)
        weights = np.arange(1, self.num_frames + 1)[None, :]
        return (windows[..., 0] * weights).sum(axis=1) - 2.0  # (M,)

    def zeros(self, shape, like):
        return np.zeros(shape, dtype=like.dtype)

    def index(self, array):
        return array


def tiny_lerobot_policy(kind: str, n_state: int = 4, image_size: int = 32):
    """A tiny real LeRobot ACT / Diffusion policy (eval mode; seeded): image + state -> 2-D action."""
    import torch
    from lerobot.configs import FeatureType, PolicyFeature
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.act.modeling_act import ACTPolicy

    common = {
        "input_features": {
            "observation.image": PolicyFeature(FeatureType.VISUAL, (3, image_size, image_size)),
            "observation.state": PolicyFeature(FeatureType.STATE, (n_state,)),
        },
        "output_features": {"action": PolicyFeature(FeatureType.ACTION, (2,))},
        "pretrained_backbone_weights": None,
        "device": "cpu",
    }
    torch.manual_seed(0)
    if kind == "act":
        cfg = ACTConfig(
            **common, dim_model=32, n_heads=2, dim_feedforward=64, n_encoder_layers=1,
            n_vae_encoder_layers=1, chunk_size=4, n_action_steps=2, latent_dim=8,
        )  # fmt: skip
        return ACTPolicy(cfg).eval()
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

    cfg = DiffusionConfig(
        **common, down_dims=(16, 32), horizon=8, n_action_steps=2, n_obs_steps=2,
        diffusion_step_embed_dim=16, spatial_softmax_num_keypoints=4, num_inference_steps=2,
        crop_shape=None, use_group_norm=True, n_groups=4,
    )  # fmt: skip
    return DiffusionPolicy(cfg).eval()


def tiny_driving_data(n: int = 12, seed: int = 0, *, episodes: int = 3, shuffle: bool = False):
    """A tiny TF++ `DrivingDataset` for `TFPPConfig.tiny()` (32 px frames, 4 waypoints): ``n``
    rows over ``episodes`` episodes, ticks 5 apart; ``shuffle`` mixes the rows' order (an
    episode's rows need not be contiguous nor in tick order)."""
    from vlaad_plugin.policies.tfpp import TFPPConfig
    from vlaad_plugin.recipes.tfpp.dataset import DrivingDataset

    rng = np.random.default_rng(seed)
    speed = rng.uniform(0, 10, n).astype(np.float32)
    steps = np.arange(1, TFPPConfig.tiny().num_waypoints + 1, dtype=np.float32)
    order = rng.permutation(n) if shuffle else np.arange(n)
    return DrivingDataset(
        {
            "frames": rng.integers(0, 256, (n, 32, 32, 3), dtype=np.uint8),
            "speed": speed,
            "command": rng.integers(0, 4, n),
            "waypoints": np.stack([speed[:, None] * steps, 0 * steps + np.zeros((n, 1))], -1),
            "target_speed": rng.uniform(0, 9, n),
            "episode": np.repeat(np.arange(episodes), n // episodes)[order],
            "tick": np.tile(np.arange(n // episodes) * 5, episodes)[order],
        }
    )
