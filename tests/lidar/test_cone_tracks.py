"""Cone tracks (services.lidar.tracks): association over a known sequence, evidence summed and tempered."""

from __future__ import annotations

import numpy as np
import pytest

from services.lidar.settings import TrackParams
from services.lidar.tracks import ConeTracks, match

CONES = np.array([[10.0, 2.0], [12.0, -2.0], [14.0, 2.1], [14.3, 2.1]])  # the last two 0.3 m apart


def _scores(k: int, j: int = 0, value: float = 1.0) -> np.ndarray:
    s = np.zeros((k, 4))
    s[:, j] = value
    return s


def test_match_is_one_to_one_nearest_first():
    a = np.array([[0.0, 0.0], [0.25, 0.0]])
    b = np.array([[0.2, 0.0], [5.0, 5.0]])
    assert match(a, b, 0.4) == [(1, 0, pytest.approx(0.05))]
    assert match(a, np.zeros((0, 2)), 0.4) == []


def test_the_same_cones_keep_their_tracks_over_a_known_sequence():
    rng = np.random.default_rng(0)
    tr = ConeTracks(TrackParams(gate_m=0.25, max_missed=3), n_classes=4, effective_points=8.0)
    ids = []
    for scan in range(5):
        order = rng.permutation(len(CONES))  # detections come in any order
        det = CONES[order] + rng.normal(0, 0.03, (len(CONES), 2))
        _, n, tid = tr.update(det, _scores(len(CONES)), np.full(len(CONES), 2.0))
        back = np.empty_like(tid)
        back[order] = tid
        ids.append(back)
        assert np.all(n == 2.0 * (scan + 1))
    assert all(np.array_equal(i, ids[0]) for i in ids)
    assert len(set(ids[0].tolist())) == 4 and len(tr) == 4


def test_a_lost_cone_ends_and_a_far_detection_starts_a_new_track():
    tr = ConeTracks(TrackParams(gate_m=0.4, max_missed=2), n_classes=4, effective_points=8.0)
    _, _, first = tr.update(CONES[:2], _scores(2), np.ones(2))
    _, _, t = tr.update(CONES[:1], _scores(1), np.ones(1))  # cone 1 missed once: kept
    assert t.tolist() == [first[0]] and len(tr) == 2
    tr.update(CONES[:1], _scores(1), np.ones(1))  # missed twice: ended
    assert len(tr) == 1
    _, n, t = tr.update(CONES[:2] + np.array([[0.0, 0.0], [0.5, 0.0]]), _scores(2), np.ones(2))
    assert t[0] == first[0] and n[0] == 4.0
    assert t[1] not in first.tolist() and n[1] == 1.0  # 0.5 m away: beyond the gate, a new track


def test_summed_evidence_is_tempered_to_max_evidence():
    tr = ConeTracks(TrackParams(max_evidence=10.0), n_classes=4, effective_points=8.0)
    for _ in range(4):
        s, n, _ = tr.update(CONES[:1], _scores(1, j=1, value=-2.0), np.array([20.0]))
    # 4 scans of 20 points count 8 effective points each: 32, tempered by 10 / 32
    assert n[0] == 80.0
    np.testing.assert_allclose(s[0], [0.0, -8.0 * 10 / 32, 0.0, 0.0])
