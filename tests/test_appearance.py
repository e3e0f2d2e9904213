"""Backgrounds, compositing and textures: hand-computed cases."""

import numpy as np
import pytest
import torch
from PIL import Image

from ponymitsuba.errors import InputError
from ponymitsuba.render.appearance import composite, load_background, texture_to_vertex_albedo, vertical_gradient


def test_composite_premultiplied_over_background():
    images = torch.tensor([[[[0.2, 0.1, 0.0, 0.5], [0.0, 0.0, 0.0, 0.0]]]])  # [1, 1, 2, 4]
    out = composite(images, torch.tensor([1.0, 0.5, 0.25]))
    assert torch.allclose(out[0, 0, 0], torch.tensor([0.2 + 0.5, 0.1 + 0.25, 0.0 + 0.125]))
    assert torch.allclose(out[0, 0, 1], torch.tensor([1.0, 0.5, 0.25]))
    with pytest.raises(InputError, match="pixels"):
        composite(images, torch.zeros(3, 3, 3))


def test_vertical_gradient_end_rows():
    g = vertical_gradient(5, 4, (1.0, 0.0, 0.0), (0.0, 0.0, 1.0))
    assert g.shape == (5, 4, 3)
    assert torch.allclose(g[0, 0], torch.tensor([1.0, 0.0, 0.0])) and torch.allclose(g[-1, 3], torch.tensor([0.0, 0.0, 1.0]))
    assert torch.allclose(g[2, 1], torch.tensor([0.5, 0.0, 0.5]))


def test_background_image_is_decoded_to_linear(tmp_path):
    path = tmp_path / "bg.png"
    Image.fromarray(np.full((8, 8, 3), 128, dtype=np.uint8)).save(path)
    bg = load_background(path, 4, 6)
    assert bg.shape == (4, 6, 3)
    assert torch.allclose(bg, torch.full((4, 6, 3), 0.2158605), atol=1e-5)  # sRGB 128 -> linear
    bad = tmp_path / "bad.png"
    bad.write_text("nope")
    with pytest.raises(InputError, match="bad.png"):
        load_background(bad, 4, 4)


def test_texture_sampled_at_vertices_bilinearly_with_gradient():
    texture = torch.zeros(2, 2, 3, requires_grad=True)
    with torch.no_grad():
        texture[0, 0] = torch.tensor([1.0, 0.0, 0.0])  # top-left texel
        texture[1, 1] = torch.tensor([0.0, 0.0, 1.0])  # bottom-right texel
    uv = torch.tensor([[0.25, 0.25], [0.75, 0.75], [0.5, 0.5]])  # texel centres, then the middle
    albedo = texture_to_vertex_albedo(texture, uv)
    assert torch.allclose(albedo[0], torch.tensor([1.0, 0.0, 0.0]))
    assert torch.allclose(albedo[1], torch.tensor([0.0, 0.0, 1.0]))
    assert torch.allclose(albedo[2], torch.tensor([0.25, 0.0, 0.25]))
    albedo[2].sum().backward()
    assert torch.allclose(texture.grad[..., 0], torch.full((2, 2), 0.25))
