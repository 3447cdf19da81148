"""Tests of torchbc.analysis.figures: feature decoding (design §2, §6), greedy reading, Figures 4 and 5."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from torchbc.analysis import features as F  # noqa: E402
from torchbc.analysis import figures as FIG  # noqa: E402
from torchbc.errors import UsageError  # noqa: E402
from torchbc.maze.render import save_figure  # noqa: E402

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"

# Bit numbers of design §2.
W_LEFT, W_FL, W_FRONT, W_FR, W_RIGHT, W_BACK = range(6)
G_FRONT, G_RIGHT, G_BACK, G_LEFT = range(6, 10)
T_LEFT, T_FL, T_FRONT, T_FR, T_RIGHT, T_BACK = range(10, 16)
LEFT, RIGHT, FORWARD = 0, 1, 2


def feat(bits, action):
    return sum(1 << b for b in bits) * 3 + action


def encode(f: dict, n_sensors: int) -> int:
    """Inverse of decode_feature, written independently from the bit layout."""
    state = sum(int(b) << i for i, b in enumerate(f["walls"]))
    if f["goal"] is not None:
        state |= 1 << (6 + ("front", "right", "back", "left").index(f["goal"]))
    if n_sensors == 16:
        state |= sum(int(b) << (10 + i) for i, b in enumerate(f["trees"]))
    return state * 3 + f["action"]


# --------------------------------------------------------------------------- decode


def test_decode_wall_front_goal_left_forward():
    f = F.decode_feature(feat([W_FRONT, G_LEFT], FORWARD), 10)
    assert f["state"] == (1 << 2) | (1 << 9)
    assert f["action"] == FORWARD
    assert f["walls"] == (False, False, True, False, False, False)
    assert f["goal"] == "left"
    assert f["trees"] == (False,) * 6


def test_decode_trees_and_all_goal_slices():
    f = F.decode_feature(feat([W_LEFT, W_BACK, G_RIGHT, T_FR, T_FRONT], RIGHT), 16)
    assert f["action"] == RIGHT
    assert f["walls"] == (True, False, False, False, False, True)
    assert f["trees"] == (False, False, True, True, False, False)
    assert f["goal"] == "right"
    for bit, name in zip((G_FRONT, G_RIGHT, G_BACK, G_LEFT), ("front", "right", "back", "left")):
        assert F.decode_feature(feat([bit], LEFT), 10)["goal"] == name
    assert F.decode_feature(feat([], LEFT), 10)["goal"] is None
    assert F.decode_feature(feat([G_FRONT, G_BACK], LEFT), 16)["goal"] is None


@pytest.mark.parametrize("n_sensors", [10, 16])
def test_decode_round_trip(n_sensors):
    d = 3 * 2**n_sensors
    rng = np.random.default_rng(0)
    idx = list(range(0, d, 7)) if n_sensors == 10 else list(rng.integers(0, d, 3000)) + [0, d - 1]
    for i in idx:
        f = F.decode_feature(int(i), n_sensors)
        if f["goal"] is not None:
            assert encode(f, n_sensors) == i
        # The raw bits re-encode whatever the goal bits say.
        state = sum(int(b) << k for k, b in enumerate(f["walls"]))
        state |= sum(int(b) << (10 + k) for k, b in enumerate(f["trees"]))
        assert state == (f["state"] & ~(0b1111 << 6))
        assert f["state"] * 3 + f["action"] == i


@pytest.mark.parametrize("bad", [-1, 3 * 1024, 10**9, 1.5, True, "3"])
def test_decode_bad_index(bad):
    with pytest.raises(UsageError, match=str(bad) if not isinstance(bad, str) else "3"):
        F.decode_feature(bad, 10)


def test_decode_bad_n_sensors():
    assert F.decode_feature(3 * 1024, 16)["state"] == 1024  # valid with trees
    with pytest.raises(UsageError, match="n_sensors"):
        F.decode_feature(0, 12)


# --------------------------------------------------------------------------- greedy


@pytest.mark.parametrize(
    "bits, n_sensors, expected",
    [
        ([G_FRONT], 10, {FORWARD}),
        ([G_FRONT, W_LEFT, W_FL, W_FR, W_RIGHT, W_BACK], 10, {FORWARD}),  # only the front cell matters
        ([G_FRONT, W_FRONT], 10, {LEFT, RIGHT}),
        ([G_FRONT, T_FRONT], 16, {LEFT, RIGHT}),
        ([G_FRONT, T_LEFT, T_FL], 16, {FORWARD}),
        ([G_LEFT], 10, {LEFT}),
        ([G_LEFT, W_LEFT], 10, {LEFT}),
        ([G_RIGHT], 16, {RIGHT}),
        ([G_BACK], 10, {LEFT, RIGHT}),
        ([], 10, set()),
        ([G_LEFT, G_RIGHT], 10, set()),
    ],
)
def test_greedy_rules(bits, n_sensors, expected):
    for a in (LEFT, RIGHT, FORWARD):
        i = feat(bits, a)
        f = F.decode_feature(i, n_sensors)
        assert F.greedy_actions(f) == expected
        assert F.is_against_greedy(i, n_sensors) == (bool(expected) and a not in expected)


def test_against_greedy_examples():
    assert F.is_against_greedy(feat([W_FRONT, G_LEFT], FORWARD), 10)  # forward into a wall, goal left
    assert not F.is_against_greedy(feat([G_FRONT], FORWARD), 10)
    assert F.is_against_greedy(feat([G_FRONT], LEFT), 10)
    assert F.is_against_greedy(feat([G_BACK], FORWARD), 10)


@pytest.mark.parametrize("n_sensors", [10, 16])
def test_mask_matches_scalar(n_sensors):
    m = F.against_greedy_mask(n_sensors)
    assert m.shape == (3 * 2**n_sensors,) and m.dtype == bool
    idx = range(m.size) if n_sensors == 10 else np.random.default_rng(1).integers(0, m.size, 4000)
    for i in idx:
        assert m[i] == F.is_against_greedy(int(i), n_sensors)


# --------------------------------------------------------------------------- weights


def test_cumulative_weight():
    rng = np.random.default_rng(2)
    w = rng.random(3072) ** 8
    c = F.cumulative_weight(w, 500)
    assert c.shape == (500,)
    assert np.all(np.diff(c) >= 0) and c[-1] <= 1.0 and c[0] > 0
    assert c[0] == pytest.approx(w.max() / w.sum())
    full = F.cumulative_weight(w, 5000)
    assert full.shape == (3072,) and full[-1] == pytest.approx(1.0)
    assert np.allclose(F.cumulative_weight(np.ones(4)), [0.25, 0.5, 0.75, 1.0])
    assert np.allclose(F.cumulative_weight(np.array([0.0, 3.0, 1.0]), 2), [0.75, 1.0])


@pytest.mark.parametrize(
    "bad",
    [np.zeros(5), np.array([1.0, -0.1]), np.array([1.0, np.nan]), np.array([np.inf]), np.zeros((2, 2)), np.array([])],
)
def test_cumulative_weight_errors(bad):
    with pytest.raises(UsageError):
        F.cumulative_weight(bad)


def test_cumulative_weight_bad_top():
    with pytest.raises(UsageError, match="top"):
        F.cumulative_weight(np.ones(3), 0)


def test_strongest_weakest_ties_and_zeros():
    w = np.array([0.0, 2.0, 1.0, 2.0, 0.0, 0.5, 1.0, 0.5, 3.0])
    s, k = F.strongest_weakest(w, 4)
    assert s.tolist() == [8, 1, 3, 2]
    assert k.tolist() == [5, 7, 2, 6]  # zeros skipped, ties by lower index
    s, k = F.strongest_weakest(w, 20)
    assert s.tolist() == [8, 1, 3, 2, 6, 5, 7, 0, 4]
    assert k.tolist() == [5, 7, 2, 6, 1, 3, 8]
    s, k = F.strongest_weakest(np.zeros(3), 2)
    assert s.tolist() == [0, 1] and k.size == 0
    with pytest.raises(UsageError):
        F.strongest_weakest(np.array([1.0, np.nan]))
    with pytest.raises(UsageError, match="n"):
        F.strongest_weakest(w, 0)


def test_against_greedy_stats():
    w = np.zeros(3 * 1024)
    against = [feat([W_FRONT, G_LEFT], FORWARD), feat([G_FRONT], LEFT), feat([G_BACK], FORWARD)]
    greedy = [feat([G_FRONT], FORWARD), feat([G_LEFT], LEFT), feat([G_RIGHT], RIGHT), feat([G_BACK], LEFT)]
    for r, i in enumerate(against):
        w[i] = 10.0 - r
    for r, i in enumerate(greedy):
        w[i] = 1.0 - 0.1 * r
    st = F.against_greedy_stats(w, 10, ranks=(2, 5))
    assert st["top_2"] == 1.0
    assert st["top_5"] == pytest.approx(3 / 5)
    assert st["base_rate"] == pytest.approx(3 / 7)
    assert st["weakest_10"] == pytest.approx(3 / 7)  # only 7 positive features
    assert st["n_positive"] == 7
    with pytest.raises(UsageError, match="needs"):
        F.against_greedy_stats(np.ones(10), 10)
    with pytest.raises(UsageError):
        F.against_greedy_stats(np.zeros(3 * 1024), 10)


# --------------------------------------------------------------------------- figures


def saved_png(fig, path) -> bytes:
    try:
        with open(path, "wb") as fh:
            save_figure(fig, fh, "png")
    finally:
        plt.close(fig)
    data = path.read_bytes()
    assert data.startswith(PNG_MAGIC)
    assert len(data) > 10_000
    return data


@pytest.mark.parametrize("n_sensors", [10, 16])
def test_figure4_png(tmp_path, n_sensors):
    rng = np.random.default_rng(3)
    d = 3 * 2**n_sensors
    base = rng.random(d)
    curves = {"i2s λ=1": base, "i2s λ=8": base**8, "xs λ=1": rng.random(d), "xs λ=8": rng.random(d) ** 8}
    fig = FIG.figure4(curves)
    ax = fig.axes[0]
    labels = [ln.get_label() for ln in ax.get_lines()]
    assert labels == list(curves) + ["spirit_o (uniform)"]
    uniform = ax.get_lines()[-1].get_ydata()
    assert uniform[-1] == pytest.approx(500 / d)
    saved_png(fig, tmp_path / "fig4.png")
    with pytest.raises(UsageError):
        FIG.figure4({})


@pytest.mark.parametrize("n_sensors", [10, 16])
def test_figure5_png(tmp_path, n_sensors):
    rng = np.random.default_rng(4)
    d = 3 * 2**n_sensors
    w = rng.random(d) ** 8
    w[rng.random(d) < 0.7] = 0.0
    w[feat([W_FRONT, G_LEFT], FORWARD)] = 10.0  # an against-greedy feature at rank 1
    fig = FIG.figure5(w, n_sensors, n=10, title=f"n_sensors={n_sensors}")
    assert len(fig.axes) == 20
    assert "against greedy" in fig.axes[0].get_xlabel()
    for ax in fig.axes:
        assert ax.get_xticks().size == 0 and ax.get_yticks().size == 0
    saved_png(fig, tmp_path / "fig5.png")


def test_figure5_few_positive_and_errors(tmp_path):
    w = np.zeros(3 * 1024)
    w[[feat([G_FRONT], FORWARD), feat([G_BACK], LEFT), feat([W_LEFT, G_RIGHT], RIGHT)]] = [3e-4, 2e-5, 1e-6]
    fig = FIG.figure5(w, 10, n=5)
    assert fig.axes[0].get_xlabel().startswith("3.00e-04")
    assert not fig.axes[3].axison  # zero weights are not drawn among the strongest
    assert fig.axes[5].get_xlabel().startswith("1.00e-06")  # weakest first in the bottom row
    saved_png(fig, tmp_path / "few.png")
    with pytest.raises(UsageError, match="needs"):
        FIG.figure5(w, 16)
    with pytest.raises(UsageError, match="n_sensors"):
        FIG.figure5(w, 11)
