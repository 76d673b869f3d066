"""Typed keys of the map slots that are filter states but no terrain feature.

The EKF-SLAM map (:class:`~gnc_client.flight.navigation.ekf_slam.NavState`) keys every 3-D slot
by an ``int64`` id. Sensor tracks take ids from their ledger's range (positive, one range per
sensor); the pseudo-landmarks below take the negative ids of :class:`PseudoLandmark`, so that no
track can ever collide with them. A pseudo-landmark is never pruned, never a ground reference for
the altimeter, never counted against the map cap as a terrain feature, and left out of the
navigation estimate that guidance reads.
"""
from __future__ import annotations

import enum

import numpy as np


class PseudoLandmark(enum.IntEnum):
    """A map slot that holds a filter state other than a terrain feature.

    The member's value is the id stored in ``NavState.landmark_ids``; code names the member, never
    the number.
    """

    #: the shared error of the Lidar-to-DEM fixes, a 3-D first-order Gauss-Markov bias (scene
    #: frame, m): consecutive fixes see one DEM error, and the slot keeps them from averaging it down
    DEM_BIAS = -7
    #: the landing site the hazard detection chose, held as a terrain point fixed to the pose of the
    #: map that chose it (scene frame, m), so absolute corrections move it with the lander
    SITE = -8


#: every pseudo-landmark key, as the ``int64`` ids the map stores
PSEUDO_LANDMARK_IDS = np.array([int(k) for k in PseudoLandmark], dtype=np.int64)


def is_pseudo_landmark(landmark_ids) -> np.ndarray:
    """Boolean mask: which of ``landmark_ids`` are pseudo-landmarks."""
    return np.isin(np.asarray(landmark_ids, dtype=np.int64), PSEUDO_LANDMARK_IDS)
