"""The motion VAE (SPEC section 4): Table 4's shapes row by row, the ablation variants, the constraint map."""

import math

import pytest
import torch

from ponymitsuba.model.motion_vae import MotionVAE, MotionVAEConfig, sinusoidal_encoding
from ponymitsuba.rig.rotations import constrain_articulation


def public_vae(**changes):
    torch.manual_seed(0)
    return MotionVAE(MotionVAEConfig(**changes), feature_dim=640, bones=20).eval()


def test_a_batch_walks_through_every_row_of_table_4():
    model = public_vae()
    n, k, b, d = 2, 10, 20, 256
    features = torch.randn(n, k, b, 640)  # bone features + positional encoding: 20 x 10 x 640 per clip
    assert sum(isinstance(m, torch.nn.TransformerEncoderLayer) for m in model.spatial_encoder.modules()) == 4
    layer = model.spatial_encoder.layers[0]
    assert layer.self_attn.num_heads == 4 and layer.linear1.out_features == 1024 and layer.activation_relu_or_gelu == 2  # GELU
    with torch.no_grad():
        tokens = model.embed(features)
        assert tokens.shape == (n, k, b, d)  # Linear(640, 256): 20 x 10 x 256
        per_frame = tokens.reshape(n * k, b, d)
        with_query = torch.cat([model.bone_feature_query.expand(n * k, 1, d), per_frame], 1)
        assert with_query.shape == (n * k, b + 1, d)  # concat BoneFeatQuery: 21 x 10 x 256
        frame_tokens = model.spatial_encoder(with_query)[:, 0].view(n, k, d)
        assert frame_tokens.shape == (n, k, d)  # E_s, keep the query token: 1 x 10 x 256 -> reshape 10 x 1 x 256
        sequence = torch.cat([model.mu_query.expand(n, 1, d), model.sigma_query.expand(n, 1, d), frame_tokens], 1)
        sequence = sequence + sinusoidal_encoding(k + 2, d)
        assert sequence.shape == (n, k + 2, d)  # concat muQuery, sigmaQuery + positional encoding: 12 x 1 x 256
        out = model.temporal_encoder(sequence)
        mu, logvar = out[:, 0], out[:, 1]
        assert mu.shape == logvar.shape == (n, d)  # E_t, keep the 2 query tokens: 2 x 1 x 256
        z = model.reparameterise(mu, logvar, torch.Generator().manual_seed(1))
        assert z.shape == (n, d)  # reparameterisation: 1 x 1 x 256
        time_tokens = model.temporal_decoder(sinusoidal_encoding(k, d).expand(n, k, d), z[:, None])
        assert time_tokens.shape == (n, k, d)  # D_t: 10 time queries attend to z: 10 x 1 x 256 -> 1 x 10 x 256
        bone_tokens = model.spatial_decoder(model.bone_queries.expand(n * k, b, d), time_tokens.reshape(n * k, 1, d))
        assert bone_tokens.shape == (n * k, b, d)  # D_s: 20 bone queries per frame: 20 x 10 x 256
        angles = constrain_articulation(model.to_angles(bone_tokens).view(n, k, b, 3))
        assert angles.shape == (n, k, b, 3)  # Linear(256, 3) -> constraint map: 20 x 10 x 3
        # the module's own path gives the same numbers as the walk
        assert torch.allclose(model.decode(z), angles, atol=1e-5)
        mu2, logvar2 = model.encode(features)
        assert torch.allclose(mu2, mu, atol=1e-5) and torch.allclose(logvar2, logvar, atol=1e-5)


@pytest.mark.parametrize("frames", [10, 20, 50])
def test_every_sequence_length_of_table_2_trains_end_to_end(frames):
    torch.manual_seed(0)
    model = MotionVAE(MotionVAEConfig(frames=frames, width=32, layers=1, heads=4, feedforward=64), feature_dim=24)
    out = model(torch.randn(3, frames, 20, 24), torch.Generator().manual_seed(0))
    assert out["angles"].shape == (3, frames, 20, 3) and out["mu"].shape == (3, 32)
    out["angles"].square().mean().backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in model.parameters() if p.requires_grad)


def test_no_spatial_variant_reads_global_features_and_decodes_a_fixed_bone_set():
    model = public_vae(variant="no_spatial")
    assert not hasattr(model, "spatial_encoder") and not hasattr(model, "spatial_decoder")
    out = model(torch.randn(2, 10, 640))  # [N, K, G]
    assert out["angles"].shape == (2, 10, 20, 3) and model.to_angles.out_features == 60


def test_per_frame_variant_has_no_latent_space():
    model = public_vae(variant="per_frame")
    assert not model.generative
    assert model(torch.randn(2, 10, 20, 640))["angles"].shape == (2, 10, 20, 3)
    with pytest.raises(TypeError, match="no latent space"):
        model.decode(torch.zeros(1, 256))


def test_angles_stay_inside_the_constraint_map_and_start_near_rest():
    model = public_vae()
    with torch.no_grad():
        angles = model.decode(model.sample_latents(8, torch.Generator().manual_seed(0), scale=50.0))
    limit = math.radians(60.0)
    assert angles.abs().max() < limit
    assert angles[..., 8:, 1:].abs().max() < 0.3 * limit + 1e-6  # leg side and twist: x0.3
    with torch.no_grad():  # the last layer starts scaled down: a fresh model decodes close to the rest pose
        assert model.decode(torch.randn(4, 256)).abs().max() < math.radians(5.0)


def test_sampling_is_seeded_and_scaled():
    model = public_vae(sample_scale=1.5)
    a = model.sample_latents(4000, torch.Generator().manual_seed(3))
    b = model.sample_latents(4000, torch.Generator().manual_seed(3))
    assert torch.equal(a, b) and abs(float(a.std()) - 1.5) < 0.01


def test_bad_configs_are_refused():
    with pytest.raises(ValueError, match="model.variant"):
        MotionVAE(MotionVAEConfig(variant="gan"), feature_dim=8)
    with pytest.raises(ValueError, match="multiple of model.heads"):
        MotionVAE(MotionVAEConfig(width=30, heads=4), feature_dim=8)
