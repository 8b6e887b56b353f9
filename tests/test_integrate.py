"""Tests of core.kinematics.integrate's settling of names across intervals (facing, arm proportions)."""

from types import SimpleNamespace

import numpy as np

from core.kinematics import integrate
from core.human import naming
from test_naming import figure


def _model(X, parents, frames, start):
    P = np.repeat(X[None], frames, axis=0)
    piece = SimpleNamespace(parents=parents, rest=X, positions=P)
    model = SimpleNamespace(piece=piece, indices=np.arange(start, start + frames),
                            link_lengths=lambda: None)
    model.named = naming.name_joints(parents, X, P)
    return model


def test_an_interval_without_an_anatomical_cue_takes_its_neighbours_facing():
    # interval A: the body faces +Y and its feet say so
    XA, pa, _ = figure(rotate=np.pi, seed=1)
    a = _model(XA, pa, 10, 0)
    assert a.named.facing_cue == "feet"
    # interval B, a moment later: turned a little, standing still, no feet (legs end at the
    # ankles): nothing in B itself says where it faces, and the default (-Y) mirrors it
    XB, pb, names_b = figure(drop=("toe.L", "toe.L_end", "toe.R", "toe.R_end"),
                             rotate=np.pi - 0.3, seed=2)
    b = _model(XB, pb, 10, 12)
    assert b.named.facing_cue == "default"
    left_hand = names_b.index("hand.L")              # the figure's own left hand
    assert b.named.names[list(b.named.source).index(left_hand)] == "hand.R"
    integrate.settle_naming([a, b], "human")
    assert b.named.names[list(b.named.source).index(left_hand)] == "hand.L"
    assert np.dot(b.named.facing, a.named.facing) > 0.99
