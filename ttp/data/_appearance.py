"""Procedural appearance of the synthetic category: per-vertex textures, shading, backgrounds.

Everything is vectorised over a batch and driven by uniform random numbers drawn per sample
(``ttp.data.synthetic`` draws them from one generator per sample), so a sample's appearance
depends on its own draws only.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from ttp.render import lambertian

from .template import CategoryTemplate

#: how many uniforms each part of the appearance takes from a sample's draws
NUM_SPOTS = 6
NUM_BLOBS = 4
NOISE_GRID = 6
TEXTURE_DRAWS = 1 + 4 * 3 + 3 + 4 + 3 + 2 + NUM_SPOTS + 1 + 3
LIGHT_DRAWS = 3
BACKGROUND_DRAWS = 6 + 1 + NUM_BLOBS * 7 + 1 + 3 * NOISE_GRID * NOISE_GRID


def _lerp(u: torch.Tensor, lo: float, hi: float) -> torch.Tensor:
    return lo + (hi - lo) * u


def hsv_to_rgb(h: torch.Tensor, s: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """HSV (hue in turns, any real; saturation and value in [0, 1]) to RGB, stacked last."""
    h = h.remainder(1.0)
    out = []
    for n in (5.0, 3.0, 1.0):
        k = (n + 6.0 * h).remainder(6.0)
        out.append(v - v * s * torch.minimum(k, 4.0 - k).clamp(0.0, 1.0))
    return torch.stack(out, dim=-1)


def vertex_colours(
    template: CategoryTemplate, u: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Mirror-symmetric per-vertex albedo from ``u (B, TEXTURE_DRAWS)`` uniforms.

    A palette around one hue gives each part (``PART_NAMES``) its base
    colour; each part then carries no pattern, stripes or spots in an accent colour. Patterns
    are functions of ``(|x|, y, z)`` on the rest template, so the texture is symmetric and moves
    with the surface when it deforms.

    Returns:
        ``(B, N, 3)`` albedo in [0, 1], and ``(B,)`` the palette's hue (in turns), which the
        background avoids.
    """
    batch = u.shape[0]
    verts = template.verts.to(u)
    rest = torch.cat((verts[:, :1].abs(), verts[:, 1:]), dim=1)  # (N, 3): (|x|, y, z)
    cursor = 0

    def take(n: int) -> torch.Tensor:
        nonlocal cursor
        out = u[:, cursor : cursor + n]
        cursor += n
        return out

    hue = take(1)  # (B, 1)
    part = take(12).reshape(batch, 4, 3)
    part_rgb = hsv_to_rgb(
        hue + _lerp(part[..., 0], -0.1, 0.1),
        _lerp(part[..., 1], 0.35, 0.9),
        _lerp(part[..., 2], 0.3, 0.95),
    )  # (B, 4, 3)
    accent = take(3)
    accent_rgb = hsv_to_rgb(
        accent[:, 0], _lerp(accent[:, 1], 0.0, 0.8), _lerp(accent[:, 2], 0.05, 1.0)
    )
    kind = (take(4) * 3).floor().clamp(max=2)  # (B, 4): 0 none, 1 stripes, 2 spots
    # stripes: bands across a random direction
    d = take(3) * 2 - 1
    d = d / d.norm(dim=-1, keepdim=True).clamp(min=1e-3)
    freq_phase = take(2)
    freq = _lerp(freq_phase[:, :1], 1.5, 4.0)
    phase = freq_phase[:, 1:] * 2 * math.pi
    wave = torch.sin(2 * math.pi * freq * (d @ rest.T) + phase)  # (B, N)
    stripes = torch.sigmoid(6.0 * wave)
    # spots: Gaussian blobs around random surface points (mirrored with the vertex)
    centre = rest[(take(NUM_SPOTS) * template.num_verts).long().clamp(max=template.num_verts - 1)]
    radius = _lerp(take(1), 0.12, 0.3)  # (B, 1)
    dist2 = ((rest[None, None] - centre[:, :, None]) ** 2).sum(-1)  # (B, S, N)
    spots = torch.exp(-dist2 / radius[..., None] ** 2).amax(1)
    spots = torch.sigmoid(10.0 * (spots - 0.5))
    strength = _lerp(take(3), 0.5, 1.0)  # (B, 3): how strongly the pattern shows
    pattern = torch.where(
        kind[..., None] == 1,
        stripes[:, None] * strength[:, :1, None],
        torch.where(kind[..., None] == 2, spots[:, None] * strength[:, 1:2, None], 0.0),
    )  # (B, 4, N)
    weights = template.parts.to(u)  # (4, N)
    colour = (1 - pattern[..., None]) * part_rgb[:, :, None] + pattern[..., None] * accent_rgb[
        :, None, None
    ]  # (B, 4, N, 3)
    albedo = (weights[None, :, :, None] * colour).sum(1)
    return albedo.clamp(0, 1), hue[:, 0]


def shade(albedo: torch.Tensor, normals: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """Lambertian shading of ``albedo (B, N, 3)`` by camera-frame ``normals (B, N, 3)``.

    The light comes from the camera's side (``u (B, LIGHT_DRAWS)``: its direction in a cone,
    and the ambient level in [0.3, 0.55]).
    """
    light = torch.stack(
        (_lerp(u[:, 0], -0.8, 0.8), _lerp(u[:, 1], -0.9, 0.5), -torch.ones_like(u[:, 0])), -1
    )
    light = light / light.norm(dim=-1, keepdim=True)
    ambient = _lerp(u[:, 2:3], 0.3, 0.55)
    return albedo * lambertian(normals, light, ambient)[..., None]


def backgrounds(u: torch.Tensor, avoid_hue: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Backgrounds ``(B, 3, H, W)``: a colour gradient, soft blobs and smooth noise.

    Colours are drawn at least a quarter turn of hue away from ``avoid_hue (B,)`` (the
    object's palette), so the object never disappears into the background.
    """
    batch = u.shape[0]
    cursor = 0

    def take(n: int) -> torch.Tensor:
        nonlocal cursor
        out = u[:, cursor : cursor + n]
        cursor += n
        return out

    def colour(c: torch.Tensor) -> torch.Tensor:  # (..., 3) uniforms to RGB
        hue = avoid_hue.reshape(batch, *([1] * (c.ndim - 2))) + _lerp(c[..., 0], 0.25, 0.75)
        return hsv_to_rgb(hue, _lerp(c[..., 1], 0.1, 0.8), _lerp(c[..., 2], 0.2, 1.0))

    # everything is smooth: compute at no more than 32 x 32 and upsample once
    low_h, low_w = min(height, 32), min(width, 32)
    ys = (2 * torch.arange(low_h, dtype=u.dtype) + 1) / low_h - 1
    xs = (2 * torch.arange(low_w, dtype=u.dtype) + 1) / low_w - 1
    gy, gx = torch.meshgrid(ys, xs, indexing="ij")  # (H, W)
    ends = colour(take(6).reshape(batch, 2, 3))  # (B, 2, 3)
    angle = take(1)[:, 0] * 2 * math.pi
    ramp = 0.5 + 0.35 * (gx * angle.cos()[:, None, None] + gy * angle.sin()[:, None, None])
    image = ends[:, 0, :, None, None] + (ends[:, 1] - ends[:, 0])[:, :, None, None] * ramp[:, None]
    blobs = take(NUM_BLOBS * 7).reshape(batch, NUM_BLOBS, 7)
    blob_rgb = colour(blobs[..., 4:7])
    for m in range(NUM_BLOBS):
        cx, cy = blobs[:, m, 0] * 2 - 1, blobs[:, m, 1] * 2 - 1
        radius = _lerp(blobs[:, m, 2], 0.1, 0.5)
        alpha = _lerp(blobs[:, m, 3], 0.2, 0.8)
        d2 = (gx - cx[:, None, None]) ** 2 + (gy - cy[:, None, None]) ** 2
        a = (alpha[:, None, None] * torch.exp(-d2 / radius[:, None, None] ** 2))[:, None]
        image = (1 - a) * image + a * blob_rgb[:, m, :, None, None]
    amplitude = _lerp(take(1), 0.03, 0.15)[:, :, None, None]
    grid = take(3 * NOISE_GRID * NOISE_GRID).reshape(batch, 3, NOISE_GRID, NOISE_GRID) * 2 - 1
    noise = F.interpolate(grid, size=(low_h, low_w), mode="bicubic", align_corners=False)
    image = image + amplitude * noise
    if (low_h, low_w) != (height, width):
        image = F.interpolate(image, size=(height, width), mode="bilinear", align_corners=False)
    return image.clamp(0, 1)
