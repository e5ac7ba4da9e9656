"""P-Net leaves out the windows that see only plain substrate stripe (``skip_plain_stripe``)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from simulators.optics import pair_seed, render_random_section
from station.errors import InputError
from station.measure.band import BLOCK_PX, busy_columns, find_stripe_band, plain_blocks
from station.measure.mtcnn import Cascade, default_model_dir, read_settings
from station.measure.mtcnn_boxes import (
    band_tiles,
    busy_tiles,
    pnet_map_size,
    pyramid_scales,
)

H, W = 480, 960


def _stripe(centre: np.ndarray, seed: int = 3, thickness_px: float = 1.5) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = rng.normal(10.0, 3.0, (H, W))
    rows = np.arange(H)[:, None]
    img += np.nan_to_num(200.0 * np.exp(-0.5 * ((rows - centre[None, :]) / thickness_px) ** 2))
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def _tilted(x: np.ndarray) -> np.ndarray:
    return 200.0 + 0.1 * x


def _bumped(x: np.ndarray, lift_px: float = 4.0) -> np.ndarray:
    """A tilted stripe lifted by a bead between columns 400 and 480."""
    bump = np.where((x >= 400) & (x < 480), lift_px * np.sin(np.pi * (x - 400) / 80.0), 0.0)
    return _tilted(x) - bump


def _plain_of(image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    band = find_stripe_band(image)
    assert band is not None and band.blocks is not None
    return band.blocks, plain_blocks(band.blocks)


def test_a_straight_stripe_is_plain_but_for_its_ends() -> None:
    blocks, plain = _plain_of(_stripe(_tilted(np.arange(W, dtype=float))))
    assert blocks.shape[0] == W // BLOCK_PX
    assert not plain[0] and not plain[-1]  # no neighbour on one side
    assert plain[1:-1].all()


def test_a_bead_lift_and_its_neighbours_are_not_plain() -> None:
    blocks, plain = _plain_of(_stripe(_bumped(np.arange(W, dtype=float))))
    middle = 0.5 * (blocks[:, 0] + blocks[:, 1])
    under = (middle > 410) & (middle < 470)
    assert not plain[under].any()
    assert plain[(middle < 360) & (middle > 30)].all() and plain[(middle > 520) & (middle < 930)].all()
    busy = busy_columns(find_stripe_band(_stripe(_bumped(np.arange(W, dtype=float)))), plain)  # type: ignore[arg-type]
    inner = busy[(busy[:, 0] > 0) & (busy[:, 1] < W - 1)]
    assert inner.shape[0] == 1 and inner[0, 0] <= 400 and inner[0, 1] >= 479  # the bump, one interval


def test_a_gap_is_busy_and_makes_its_neighbours_busy() -> None:
    x = np.arange(W, dtype=float)
    centre = _tilted(x)
    centre[(x >= 600) & (x < 640)] = np.nan  # the stripe broken: black glue, a shadow
    band = find_stripe_band(_stripe(centre))
    assert band is not None and band.blocks is not None
    plain = plain_blocks(band.blocks)
    busy = busy_columns(band, plain)
    covering = busy[(busy[:, 0] <= 600) & (busy[:, 1] >= 639)]
    assert covering.shape[0] == 1
    # the lit blocks on both sides of the missing ones (592-607, 640-655) are busy too
    assert covering[0, 0] <= 600 // BLOCK_PX * BLOCK_PX and covering[0, 1] >= 640 + BLOCK_PX - 1


def test_a_curved_stripe_or_a_short_one_has_nothing_plain_to_leave_out() -> None:
    x = np.arange(W, dtype=float)
    _, plain = _plain_of(_stripe(300.0 - 160.0 * np.sin(np.pi * x / W)))
    assert plain.mean() < 0.3
    centre = np.full(W, np.nan)
    centre[100:200] = 240.0  # 6 blocks: no line to judge them by
    _, plain = _plain_of(_stripe(centre))
    assert not plain.any()


def _window_touches(first_px: np.ndarray, step: float, lo: object, hi: object, m: float) -> np.ndarray:
    """Does the cell's 12-px window [2k s, (2k + 12) s) overlap [lo - m, hi + 1 + m) (arrays broadcast)?"""
    top, bottom = first_px * step, (first_px + 12) * step
    return np.asarray((bottom > np.asarray(lo) - m) & (top < np.asarray(hi) + 1 + m))


def test_busy_tiles_hold_every_cell_whose_window_reaches_a_busy_column_once() -> None:
    image = _stripe(_bumped(np.arange(W, dtype=float)))
    band = find_stripe_band(image)
    assert band is not None and band.blocks is not None
    busy = busy_columns(band, plain_blocks(band.blocks))
    used = 0
    for scale in pyramid_scales(H, W, 24.0, 0.709):
        hs, ws = math.ceil(H * scale), math.ceil(W * scale)
        tiles = busy_tiles(band, busy, (H, W), (hs, ws), 0.0)
        if tiles == band_tiles(band, (H, W), (hs, ws), 0.0):
            continue  # a small level, or one where leaving columns out costs as much: the usual tiles
        used += 1
        count = np.zeros((pnet_map_size(hs), pnet_map_size(ws)), int)
        for (r0, r1), (c0, c1) in tiles:
            count[r0 : r1 + 1, c0 : c1 + 1] += 1
        assert count.max() <= 1
        default = np.zeros_like(count)
        for (r0, r1), (c0, c1) in band_tiles(band, (H, W), (hs, ws), 0.0):
            default[r0 : r1 + 1, c0 : c1 + 1] = 1
        assert count.sum() < default.sum()  # used only where it scans less
        blocks = band.blocks.astype(float)
        rows_hit = _window_touches(
            2.0 * np.arange(count.shape[0])[:, None], H / hs, blocks[:, 2], blocks[:, 3], 0.0
        )
        cols_hit = _window_touches(
            2.0 * np.arange(count.shape[1])[:, None], W / ws, blocks[:, 0], blocks[:, 1], 0.0
        )
        touching = np.einsum("rb,cb->rc", rows_hit.astype(int), cols_hit.astype(int)) > 0
        reach = np.zeros(count.shape[1], bool)
        for lo, hi in busy:
            reach |= _window_touches(2.0 * np.arange(count.shape[1]), W / ws, float(lo), float(hi), 0.0)
        # every cell whose window touches the stripe and reaches a busy column is scanned; no column
        # whose windows reach none
        assert np.all(count[touching & reach[None, :]] == 1)
        assert not count[:, ~reach].any()
    assert used >= 2  # the large levels leave columns out; small ones are scanned whole


def test_the_shipped_cascade_skips_plain_stripe_and_finds_the_same_beads() -> None:
    assert read_settings(default_model_dir())["skip_plain_stripe"] is True
    on, off = Cascade(), Cascade(skip_plain_stripe=False)
    assert on.skip_plain_stripe and not off.skip_plain_stripe
    assert not Cascade(stripe_band=False).skip_plain_stripe  # it needs the band's blocks
    # tuning set 930000 item 200: a 3.3 x 0.57 mm blue bead, the lowest lift of the set (under 1 px off
    # the line; only its thickening marks it); item 171: a flat one; and a frame without a bead
    images = [render_random_section(pair_seed(930000, k), glue=None).right for k in (200, 171)]
    images.append(render_random_section(881232, glue="black", bead_present=False).left)
    fewer = 0
    for image in images:
        assert [d.to_dict() for d in on.detect(image)] == [d.to_dict() for d in off.detect(image)]
        fewer += len(on.stage1(image)) < len(off.stage1(image))
    assert on.detect(images[0]) and fewer >= 2


@pytest.mark.parametrize("bad", ["yes", 1, None])
def test_a_bad_skip_setting_names_itself(bad: object) -> None:
    if bad is None:
        assert Cascade(skip_plain_stripe=None).skip_plain_stripe  # None: the models' cascade.json
        return
    with pytest.raises(InputError, match="skip_plain_stripe"):
        Cascade(skip_plain_stripe=bad)  # type: ignore[arg-type]
