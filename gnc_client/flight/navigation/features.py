"""Feature extraction, matching and the track ledger (paper Sec. 2.2.1).

Detectors (``FeatureConfig.detector``, a string):

* ``"orb"``: ORB with ``fastThreshold=5``.  OpenCV's default of 20 finds almost nothing on
  rendered snow (domain-facts: 0 correct matches on smooth fractal snow).  Keypoints are
  about 0.75 px off, so the filter uses ~1 px pixel noise for ORB.
* ``"sift"``: SIFT with ``contrastThreshold=0.01`` (default 0.04 is too strict on low-contrast
  snow); ~0.2 px error, about 2x slower than ORB.
* ``"akaze"``: AKAZE with a lowered threshold.  We pin ``opencv-python-headless<5`` because
  OpenCV 5.x moved AKAZE to contrib.
* SURF, which the paper prefers, is patented/non-free in OpenCV (``xfeatures2d`` built with
  ``OPENCV_ENABLE_NONFREE``) and is not offered.

Every sensor becomes an 8-bit image first: optical frames as they come, thermal radiance or
temperature (float32) through a robust percentile stretch (:func:`to_uint8`), Lidar through an
elevation image rendered as greyscale (:func:`lidar_elevation_image`, higher = brighter).

Frame-to-frame matching: k-NN with Lowe's ratio test, mutual uniqueness, then RANSAC on a
homography (default) or an essential matrix.  ``cv2.findEssentialMat`` can raise ``cv2.error``
inside ``solvePoly``: it is caught and treated as "no model" (no matches kept).  Near the focus of
expansion wrong matches still pass RANSAC, so the filter gates again (Mahalanobis).

:class:`TrackLedger` keeps each track's history ``(frame_index, u_px, v_px, t_s)``.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

DETECTORS = ("orb", "sift", "akaze")


@dataclass(frozen=True)
class FeatureConfig:
    detector: str = "orb"
    max_features: int = 1500
    ratio: float = 0.8
    ransac_model: str = "homography"      # or "essential" (needs intrinsics)
    ransac_threshold_px: float = 2.0
    orb_fast_threshold: int = 5
    sift_contrast_threshold: float = 0.01
    akaze_threshold: float = 2e-4
    min_detect_side_px: int = 160          # smaller frames are upsampled before detection

    def __post_init__(self) -> None:
        if self.detector.lower() not in DETECTORS:
            raise ValueError(f"FeatureConfig.detector must be one of {DETECTORS}, got {self.detector!r}")
        if self.ransac_model not in ("homography", "essential"):
            raise ValueError(f"FeatureConfig.ransac_model must be 'homography' or 'essential', got {self.ransac_model!r}")
        if not (0.0 < self.ratio <= 1.0):
            raise ValueError(f"FeatureConfig.ratio must be in (0, 1], got {self.ratio!r}")
        if int(self.max_features) < 1:
            raise ValueError(f"FeatureConfig.max_features must be >= 1, got {self.max_features!r}")


@dataclass(frozen=True)
class Features:
    keypoints_px: np.ndarray      # (N, 2) u, v
    descriptors: np.ndarray       # (N, D) uint8 (binary) or float32
    binary: bool

    def __len__(self) -> int:
        return int(self.keypoints_px.shape[0])


def make_detector(config: FeatureConfig):
    name = config.detector.lower()
    if name == "orb":
        return cv2.ORB_create(nfeatures=int(config.max_features), fastThreshold=int(config.orb_fast_threshold))
    if name == "sift":
        return cv2.SIFT_create(nfeatures=int(config.max_features), contrastThreshold=float(config.sift_contrast_threshold))
    return cv2.AKAZE_create(threshold=float(config.akaze_threshold))


def to_uint8(image: np.ndarray, low_percentile: float = 1.0, high_percentile: float = 99.0) -> np.ndarray:
    """Robust 8-bit version of any single-channel image (float radiance, temperature, elevation).

    The [p_low, p_high] percentile range of the finite pixels maps to [0, 255]; NaN/inf pixels
    become 0 so that hot pixels or Lidar holes do not compress the contrast.  A constant image
    gives all zeros.
    """
    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] in (3, 4):
        img = cv2.cvtColor(img[..., :3].astype(np.float32), cv2.COLOR_RGB2GRAY)
    if img.ndim != 2:
        raise ValueError(f"to_uint8: image must be 2-D (or HxWx3), got shape {img.shape}")
    if img.dtype == np.uint8:
        return img
    f = img.astype(np.float32)
    finite = np.isfinite(f)
    if not finite.any():
        return np.zeros(f.shape, np.uint8)
    lo, hi = np.percentile(f[finite], [low_percentile, high_percentile])
    if not hi > lo:
        return np.zeros(f.shape, np.uint8)
    out = (np.where(finite, f, lo) - lo) * (255.0 / (hi - lo))
    return np.clip(out, 0, 255).astype(np.uint8)


def lidar_elevation_image(points_sensor_m: np.ndarray, R_scene_sensor: np.ndarray | None = None) -> np.ndarray:
    """Greyscale elevation image of an organised Lidar frame (H, W, 3) in the sensor frame.

    The elevation is the scene "up" component of each point relative to the sensor, computed with
    the estimated sensor attitude ``R_scene_sensor`` (without it: minus the boresight depth, which
    is the same for a nadir-looking Lidar).  Holes (NaN) stay black.
    """
    pts = np.asarray(points_sensor_m, dtype=np.float64)
    if pts.ndim != 3 or pts.shape[2] != 3:
        raise ValueError(f"lidar_elevation_image: points_sensor_m must be (H, W, 3), got {pts.shape}")
    if R_scene_sensor is None:
        elev = -pts[..., 2]
    else:
        elev = pts @ np.asarray(R_scene_sensor, float)[2, :]
    return to_uint8(elev)


def lidar_relief_image(points_sensor_m: np.ndarray, R_scene_sensor: np.ndarray, sigma_beams: float = 6.0,
                       levels_per_sigma: float = 40.0, return_spread: bool = False):
    """Greyscale *local relief* of an organised Lidar frame: the elevation (scene "up" of each point,
    with the estimated sensor attitude) minus its Gaussian average over ``sigma_beams`` beams, grey
    128 at zero and ``levels_per_sigma`` grey levels per robust standard deviation of the relief.

    Why not the elevation itself (:func:`lidar_elevation_image`): stretched min-max over a frame
    that spans a canyon flank, the metre-scale relief a feature detector needs gets a few grey
    levels, and at 1.3-1.5 km ORB found 0-11 features per frame, whose few matches were 20-70 m
    apart on the ground. The relief image gives ~1250 features per 128 x 128 frame. The scale is
    robust (median absolute relief), so frames a second apart that see nearly the same ground get
    nearly the same grey levels. Holes (NaN) are grey 128 and do not enter the average.
    ``return_spread``: also that robust spread (metres), to tell relief from range noise.
    """
    pts = np.asarray(points_sensor_m, dtype=np.float64)
    if pts.ndim != 3 or pts.shape[2] != 3:
        raise ValueError(f"lidar_relief_image: points_sensor_m must be (H, W, 3), got {pts.shape}")
    if not (np.isfinite(sigma_beams) and sigma_beams > 0):
        raise ValueError(f"lidar_relief_image: sigma_beams must be > 0, got {sigma_beams!r}")
    elev = pts @ np.asarray(R_scene_sensor, float)[2, :]
    ok = np.isfinite(elev)
    if not ok.any():
        flat = np.full(elev.shape, 128, np.uint8)
        return (flat, 0.0) if return_spread else flat
    values = np.where(ok, elev, 0.0)
    weight = cv2.GaussianBlur(ok.astype(np.float64), (0, 0), sigma_beams)
    smooth = cv2.GaussianBlur(values, (0, 0), sigma_beams) / np.maximum(weight, 1e-6)
    relief = np.where(ok, elev - smooth, 0.0)
    spread = 1.4826 * float(np.median(np.abs(relief[ok]))) + 1e-6
    img = np.clip(128.0 + levels_per_sigma * relief / spread, 0, 255).astype(np.uint8)
    return (img, spread) if return_spread else img


def organised_points_at(points_sensor_m: np.ndarray, uv_px: np.ndarray) -> np.ndarray:
    """Bilinear 3-D point (k, 3) of an organised Lidar frame (H, W, 3) at sub-beam pixels ``uv_px``
    (k, 2; u = column, v = row); NaN where one of the four beams around is missing.

    The nearest beam is up to 0.7 beam from the keypoint, and each frame's beams hit other ground
    points: at the true poses of two default-scene descents, the nearest-beam points of a track's
    two sightings 1 s apart were a median 1.5-2 beams apart, bilinear ones about 1 beam.
    """
    pts = np.asarray(points_sensor_m, float)
    if pts.ndim != 3 or pts.shape[2] != 3:
        raise ValueError(f"organised_points_at: points_sensor_m must be (H, W, 3), got {pts.shape}")
    H, W = pts.shape[:2]
    uv = np.asarray(uv_px, float).reshape(-1, 2)
    u = np.clip(uv[:, 0], 0.0, max(W - 1 - 1e-9, 0.0))
    v = np.clip(uv[:, 1], 0.0, max(H - 1 - 1e-9, 0.0))
    u0 = np.minimum(np.floor(u).astype(np.int64), max(W - 2, 0))
    v0 = np.minimum(np.floor(v).astype(np.int64), max(H - 2, 0))
    u1, v1 = np.minimum(u0 + 1, W - 1), np.minimum(v0 + 1, H - 1)
    fu, fv = (u - u0)[:, None], (v - v0)[:, None]
    return (pts[v0, u0] * (1 - fu) * (1 - fv) + pts[v0, u1] * fu * (1 - fv)
            + pts[v1, u0] * (1 - fu) * fv + pts[v1, u1] * fu * fv)


def organised_normals(points_sensor_m: np.ndarray, rows, cols, step_px: int = 2) -> np.ndarray:
    """Unit surface normals (k, 3, sensor frame, facing the sensor) at pixels ``(rows, cols)`` of an
    organised Lidar frame (H, W, 3), from the cross product of the central differences
    ``step_px`` beams either side (clamped at the border). NaN where a neighbour is missing.
    """
    pts = np.asarray(points_sensor_m, float)
    if pts.ndim != 3 or pts.shape[2] != 3:
        raise ValueError(f"organised_normals: points_sensor_m must be (H, W, 3), got {pts.shape}")
    H, W = pts.shape[:2]
    r = np.asarray(rows, np.int64).reshape(-1)
    c = np.asarray(cols, np.int64).reshape(-1)
    du = pts[r, np.minimum(c + step_px, W - 1)] - pts[r, np.maximum(c - step_px, 0)]
    dv = pts[np.minimum(r + step_px, H - 1), c] - pts[np.maximum(r - step_px, 0), c]
    n = np.cross(du, dv)
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        n = np.where(norm > 0, n / norm, np.nan)
    flip = np.einsum("ij,ij->i", n, pts[r, c]) > 0
    n[flip] *= -1.0
    return n


def depth_step_mask(points_sensor_m: np.ndarray, rows, cols, pixel_angle_rad: float, sigma_range_m: float,
                    step_px: int = 2) -> np.ndarray:
    """True where pixel ``(rows, cols)`` of an organised Lidar frame sits on a depth step.

    The test is the second difference of the range over ``step_px`` beams either way, in u and v.
    On any surface the beams meet smoothly it is a fraction of the beam spacing; at an occlusion
    edge (a canyon rim over the floor) it is the step itself. A keypoint there marks the edge,
    which moves over the ground as the viewpoint moves, so it is no fixed landmark. Steps over
    half the spacing ``range * pixel_angle * step_px`` (at least 6 range sigmas) count; a missing
    neighbour counts as a step too.
    """
    pts = np.asarray(points_sensor_m, float)
    if pts.ndim != 3 or pts.shape[2] != 3:
        raise ValueError(f"depth_step_mask: points_sensor_m must be (H, W, 3), got {pts.shape}")
    H, W = pts.shape[:2]
    rng = np.linalg.norm(pts, axis=2)
    r = np.asarray(rows, np.int64).reshape(-1)
    c = np.asarray(cols, np.int64).reshape(-1)
    r0 = rng[r, c]
    d2u = rng[r, np.minimum(c + step_px, W - 1)] + rng[r, np.maximum(c - step_px, 0)] - 2.0 * r0
    d2v = rng[np.minimum(r + step_px, H - 1), c] + rng[np.maximum(r - step_px, 0), c] - 2.0 * r0
    limit = np.maximum(0.5 * r0 * pixel_angle_rad * step_px, 6.0 * sigma_range_m)
    with np.errstate(invalid="ignore"):
        step = ~(np.abs(d2u) <= limit) | ~(np.abs(d2v) <= limit)
    return step


def organise_points(points_sensor_m: np.ndarray, shape: tuple[int, int], hfov_rad: float) -> np.ndarray:
    """Bin an unorganised cloud (N, 3) into an (H, W, 3) grid by beam angle (pinhole-like).

    Cells hit more than once keep the nearest point; empty cells are NaN.
    """
    pts = np.asarray(points_sensor_m, float).reshape(-1, 3)
    H, W = shape
    f = 0.5 * W / np.tan(0.5 * hfov_rad)
    ok = np.all(np.isfinite(pts), axis=1) & (pts[:, 2] > 0)
    p = pts[ok]
    u = np.round(f * p[:, 0] / p[:, 2] + 0.5 * (W - 1)).astype(np.int64)
    v = np.round(f * p[:, 1] / p[:, 2] + 0.5 * (H - 1)).astype(np.int64)
    inside = (u >= 0) & (u < W) & (v >= 0) & (v < H)
    p, u, v = p[inside], u[inside], v[inside]
    order = np.argsort(-p[:, 2])                   # far first, so the nearest write wins
    grid = np.full((H, W, 3), np.nan)
    grid[v[order], u[order]] = p[order]
    return grid


def detect(image: np.ndarray, config: FeatureConfig, detector=None, mask: np.ndarray | None = None) -> Features:
    """Keypoints and descriptors of one image (any dtype: converted with :func:`to_uint8`)."""
    img = to_uint8(image)
    # ORB's 31 px border leaves nothing of a 64 x 48 thermal frame: detect on an upsampled copy
    scale = max(1, int(np.ceil(config.min_detect_side_px / max(min(img.shape), 1))))
    if scale > 1:
        img = cv2.resize(img, (img.shape[1] * scale, img.shape[0] * scale), interpolation=cv2.INTER_LINEAR)
        if mask is not None:
            mask = cv2.resize(mask, (img.shape[1], img.shape[0]), interpolation=cv2.INTER_NEAREST)
    det = detector if detector is not None else make_detector(config)
    if config.detector.lower() == "akaze":
        # AKAZE has no feature budget of its own: keep the strongest max_features responses
        kps = det.detect(img, mask)
        if len(kps) > config.max_features:
            kps = sorted(kps, key=lambda k: -k.response)[:config.max_features]
        kps, desc = det.compute(img, kps)
    else:
        kps, desc = det.detectAndCompute(img, mask)
    binary = config.detector.lower() in ("orb", "akaze")
    if desc is None or not kps:
        return Features(np.zeros((0, 2)), np.zeros((0, 32), np.uint8 if binary else np.float32), binary)
    # keypoint (u, v) of the upsampled copy back to the original pixel grid (centres at integers)
    uv = (np.array([k.pt for k in kps], dtype=np.float64) + 0.5) / scale - 0.5
    return Features(uv, desc, binary)


def ratio_match(a: Features, b: Features, ratio: float = 0.8) -> np.ndarray:
    """Index pairs (M, 2) ``[i_a, i_b]`` passing Lowe's ratio test, each ``i_b`` used once."""
    if len(a) < 2 or len(b) < 2:
        return np.zeros((0, 2), np.int64)
    matcher = cv2.BFMatcher(cv2.NORM_HAMMING if a.binary else cv2.NORM_L2)
    knn = matcher.knnMatch(a.descriptors, b.descriptors, k=2)
    pairs = [(m[0].queryIdx, m[0].trainIdx, m[0].distance) for m in knn
             if len(m) == 2 and m[0].distance < ratio * m[1].distance]
    if not pairs:
        return np.zeros((0, 2), np.int64)
    arr = np.array(pairs)
    order = np.argsort(arr[:, 2])                      # best first, then drop repeated targets
    arr = arr[order]
    _, first = np.unique(arr[:, 1], return_index=True)
    arr = arr[np.sort(first)]
    return arr[:, :2].astype(np.int64)


def ransac_inliers(pts_a: np.ndarray, pts_b: np.ndarray, model: str = "homography", threshold_px: float = 2.0,
                   K: np.ndarray | None = None, rng_seed: int = 0) -> tuple[np.ndarray, np.ndarray | None]:
    """Inlier mask of matched points under a homography or an essential matrix.

    Returns ``(mask (M,) bool, model matrix or None)``; fewer than the minimal set, a degenerate
    configuration or a ``cv2.error`` (``findEssentialMat``'s ``solvePoly`` assertion) all give
    an all-False mask and ``None``.
    """
    a = np.ascontiguousarray(pts_a, dtype=np.float64).reshape(-1, 2)
    b = np.ascontiguousarray(pts_b, dtype=np.float64).reshape(-1, 2)
    n = a.shape[0]
    none = (np.zeros(n, bool), None)
    cv2.setRNGSeed(int(rng_seed))                      # RANSAC draws from OpenCV's RNG: seed it
    try:
        if model == "homography":
            if n < 4:
                return none
            Hm, mask = cv2.findHomography(a, b, cv2.RANSAC, float(threshold_px), maxIters=2000, confidence=0.999)
        elif model == "essential":
            if K is None:
                raise ValueError("ransac_inliers: model='essential' needs the intrinsics matrix K")
            if n < 5:
                return none
            Hm, mask = cv2.findEssentialMat(a, b, np.asarray(K, float), method=cv2.RANSAC, prob=0.999,
                                            threshold=float(threshold_px))
            if Hm is not None and Hm.shape != (3, 3):
                Hm = Hm[:3]          # several solutions stacked: keep the best-supported first
        else:
            raise ValueError(f"ransac_inliers: model must be 'homography' or 'essential', got {model!r}")
    except cv2.error:
        return none
    if Hm is None or mask is None:
        return none
    return mask.reshape(-1).astype(bool), Hm


def match_frames(a: Features, b: Features, config: FeatureConfig, K: np.ndarray | None = None) -> np.ndarray:
    """Ratio test + RANSAC: index pairs (M, 2) of inlier matches from frame a to frame b."""
    pairs = ratio_match(a, b, config.ratio)
    if len(pairs) == 0:
        return pairs
    mask, _ = ransac_inliers(a.keypoints_px[pairs[:, 0]], b.keypoints_px[pairs[:, 1]], config.ransac_model,
                             config.ransac_threshold_px, K)
    return pairs[mask]


@dataclass
class Track:
    track_id: int
    history: list = field(default_factory=list)     # (frame_index, u_px, v_px, t_s)

    @property
    def length(self) -> int:
        return len(self.history)

    @property
    def last_px(self) -> np.ndarray:
        return np.array(self.history[-1][1:3])


@dataclass(frozen=True)
class TrackObservation:
    """Tracks seen in one frame: ids, pixels, and whether each is new in this frame."""

    t_s: float
    frame_index: int
    track_ids: np.ndarray     # (K,) int64
    uv_px: np.ndarray         # (K, 2)
    is_new: np.ndarray        # (K,) bool
    n_features: int
    n_matched: int


class TrackLedger:
    """Frame-to-frame tracks for one sensor.

    Each call of :meth:`update` detects features, matches them to the previous frame (ratio test
    and RANSAC), continues the matched tracks and opens new ones for the unmatched features.
    Ids are ``id_base + counter`` so that the optical, thermal and Lidar ledgers never collide in
    the filter's map.  Tracks not seen in the latest frame are closed and dropped from
    :attr:`tracks` after ``keep_closed_frames`` frames.
    """

    def __init__(self, config: FeatureConfig = FeatureConfig(), id_base: int = 0, keep_closed_frames: int = 2):
        self.config = config
        self.id_base = int(id_base)
        self.keep_closed_frames = int(keep_closed_frames)
        self._detector = make_detector(config)
        self._next = 0
        self._frame_index = -1
        self._prev: Features | None = None
        self._prev_ids: np.ndarray = np.zeros(0, np.int64)
        self.tracks: dict[int, Track] = {}

    def reset(self) -> None:
        """Forget the previous frame (after a gap): the next frame starts new tracks only."""
        self._prev = None
        self._prev_ids = np.zeros(0, np.int64)

    def update(self, image: np.ndarray, t_s: float, K: np.ndarray | None = None,
               mask: np.ndarray | None = None) -> TrackObservation:
        feats = detect(image, self.config, self._detector, mask)
        return self.update_features(feats, t_s, K)

    def update_features(self, feats: Features, t_s: float, K: np.ndarray | None = None) -> TrackObservation:
        self._frame_index += 1
        fi = self._frame_index
        ids = np.full(len(feats), -1, np.int64)
        n_matched = 0
        if self._prev is not None and len(feats) and len(self._prev):
            pairs = match_frames(self._prev, feats, self.config, K)
            ids[pairs[:, 1]] = self._prev_ids[pairs[:, 0]]
            n_matched = len(pairs)
        is_new = ids < 0
        n_new = int(is_new.sum())
        ids[is_new] = self.id_base + self._next + np.arange(n_new)
        self._next += n_new
        for tid, (u, v) in zip(ids.tolist(), feats.keypoints_px.tolist()):
            tr = self.tracks.get(tid)
            if tr is None:
                tr = self.tracks[tid] = Track(tid)
            tr.history.append((fi, u, v, float(t_s)))
        stale = [tid for tid, tr in self.tracks.items() if fi - tr.history[-1][0] > self.keep_closed_frames]
        for tid in stale:
            del self.tracks[tid]
        self._prev, self._prev_ids = feats, ids
        return TrackObservation(float(t_s), fi, ids, feats.keypoints_px.copy(), is_new, len(feats), n_matched)
