"""Lidar-to-DEM terrain-relative fix: the Lidar cloud registered against the orbital DEM.

After the paper's ref. [39]: a Lidar elevation map matched to the elevation map the lander
carries gives an *absolute* position.  Here the cloud (scene frame, placed with the estimated
pose) is registered by a translation ``t = (dx, dy, dz)`` onto the surface ``z = D(x, y)`` of
the prior DEM:

    e_i(t) = (p_z,i + dz) - D(p_x,i + dx, p_y,i + dy)            (vertical residual)

1. coarse search over ``(dx, dy)`` on a grid spanning ``n_sigma`` horizontal sigmas (``dz`` by the
   median residual, cost the trimmed sum of squares), which keeps a 20 m initial error on a
   canyon flank from falling into the wrong valley of a local fit;
2. Gauss-Newton with Huber weights from the best cell, ``J_i = [-D_x, -D_y, 1]``.
3. if the grid posterior (likelihood ``exp(-dSSE / 2 s^2 k)``, ``k`` points per DEM-error patch)
   is much wider than the local fit's covariance, the fix is that posterior's mean and spread:
   along a canyon axis the cost has several dips and the local curvature of one is no sigma.

The translation is the estimate's error: ``t = dp + M dtheta`` (the cloud turns about the
body with an attitude error), so the filter uses it as ``z = t``, ``h = 0`` and

    H = [I_3, 0, M, 0, 0],   M = (J^T W J)^-1 sum_i w_i J_i^T (a_i x J_i)^T

with ``a_i`` the point relative to the body origin (:func:`translation_attitude_jacobian`).  The
covariance is the residual scale times ``(J^T W J)^-1``, inflated by the number of points per
independent DEM error patch (the DEM error is correlated over ``correlation_m``: thousands of
points on a few patches do not average it down).

**Tilt.** From high gate the lever arms are long: at 1700 m range an attitude error of 0.4 deg
tilts a 800 m cloud by a height ramp of +-2.5 m, which no translation removes. On a canyon a
shift along the axis then fits that ramp better than the true shift, and the fix lands tens of
metres the wrong way. With ``tilt_sigma_rad`` > 0 both steps also fit a tilt ``psi`` about
the body's horizontal axes, which moves point i's height by ``psi_x a_y - psi_y a_x``, under a
zero-mean prior of that sigma (ridge least squares per grid cell; two more columns in
Gauss-Newton). Its horizontal share is left to the translation, and ``M`` is computed with the
tilt columns in the normal equations, so the filter still sees how the fix answers the attitude.

**Bootstrap.** An empirical check of the covariance: with ``bootstrap_draws`` the fit is
repeated on copies of the DEM window with a new draw of the advertised error model
(:func:`scenes.dem_error.correlated_error`), and the spread of those fits about the fit is added to
its covariance: anisotropic, large along a canyon's axis and small across it, and wide where the
window holds several dips.

**Relief the DEM error makes.** The normal matrix sums the DEM's slopes at the points, and those
include the slopes of the DEM's own height error: a field of sigma 0.5 m correlated over 8 m has
slopes of about 0.09 in every direction, more than a canyon floor has along its axis. Read as
relief, they make the fit sure of a direction the terrain leaves open. Worse, the error's own
energy changes with the shift (the sum of squares picks up a dip wherever the error happens to
fit), so the fit lands in such a dip a few metres off even where the terrain has some relief:
with noisy regressors the least-squares variance is not ``sigma^2 / I`` but grows as
``(T + N) / T^2``, ``T`` the terrain's information and ``N`` the error's. Per principal direction
of the fit's horizontal information ``I``: ``N = sigma_g^2 sum(w) / (s^2 k)`` with ``sigma_g^2`` =
:attr:`DemGrid.error_gradient_variance`; ``T = I - margin' N`` (``margin' = 1 + margin /
sqrt(patches)``: the slope energy of that many independent patches scatters by about
``1 / sqrt(patches)`` of itself); the information kept is ``T^2 / (T + N)``, and a direction with
none left gets the search window's variance, ``(half-width + correlation)^2``. The coarse search
spans at least ``min_search_correlations`` correlation lengths, so a second dip is seen even
when the filter's sigma is small.

**Competing dips.** The same error energy decides between dips: where the terrain repeats
itself along a canyon (ridges, domes, a wall's steps), two offsets tens of metres apart can fit
the cloud alike, and which one wins is the DEM error's choice. Between two offsets more than a
correlation length apart the error's sum of squares differs by about
``sigma_sse = 2 k sigma^2 sqrt(patches)`` (``k`` points per patch), so every local minimum of the
coarse search weighs ``exp(-(dSSE / sigma_sse)^2 / 2)`` against the best, and the fix's horizontal
covariance is at least the weighted second moment of their offsets about the best
(:func:`_competing_dips`): an ambiguous fix is never applied with the sigma of its best dip.

:class:`DemGrid` is the DEM as a bilinear surface with its gradient (vectorised).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from scenes.dem_error import correlated_error


@dataclass(frozen=True)
class DemGrid:
    """Heights on a regular grid; cell (row i, col j) centred at ``(x0_m + j cell, y0_m + i cell)``.

    Rows run south to north (increasing y).  ``sigma_m`` is the DEM's height error and
    ``correlation_m`` the length over which that error is correlated.
    """

    heights_m: np.ndarray
    x0_m: float
    y0_m: float
    cell_m: float
    sigma_m: float = 1.0
    correlation_m: float = 16.0

    def __post_init__(self) -> None:
        h = np.asarray(self.heights_m)
        if h.ndim != 2 or min(h.shape) < 2:
            raise ValueError(f"DemGrid.heights_m must be 2-D and at least 2x2, got shape {h.shape}")
        for name in ("cell_m", "sigma_m", "correlation_m"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"DemGrid.{name} must be finite and > 0, got {v!r}")
        object.__setattr__(self, "heights_m", np.ascontiguousarray(h, dtype=np.float64))

    def sample(self, x_m, y_m):
        """Bilinear height and gradient ``(z, dz/dx, dz/dy)`` at points (any shape); NaN outside."""
        x = np.asarray(x_m, float)
        y = np.asarray(y_m, float)
        h = self.heights_m
        ny, nx = h.shape
        c = (x - self.x0_m) / self.cell_m
        r = (y - self.y0_m) / self.cell_m
        inside = (c >= 0) & (c <= nx - 1) & (r >= 0) & (r <= ny - 1)
        c = np.where(inside, c, 0.0)
        r = np.where(inside, r, 0.0)
        j = np.minimum(c.astype(np.int64), nx - 2)
        i = np.minimum(r.astype(np.int64), ny - 2)
        fc, fr = c - j, r - i
        z00, z01 = h[i, j], h[i, j + 1]
        z10, z11 = h[i + 1, j], h[i + 1, j + 1]
        top = z00 + fc * (z01 - z00)
        bot = z10 + fc * (z11 - z10)
        z = top + fr * (bot - top)
        dzdx = ((1 - fr) * (z01 - z00) + fr * (z11 - z10)) / self.cell_m
        dzdy = (bot - top) / self.cell_m
        nan = np.nan
        return np.where(inside, z, nan), np.where(inside, dzdx, nan), np.where(inside, dzdy, nan)

    def height(self, x_m: float, y_m: float) -> float:
        return float(self.sample(x_m, y_m)[0])

    @property
    def error_gradient_variance(self) -> float:
        """Variance of one horizontal component of the DEM error's gradient, (m/m)^2.

        The error model of :mod:`scenes.dem_error` (covariance ``sigma^2 exp(-r^2 / (4 rho^2))``,
        ``rho = correlation_m / 2``) differenced over one cell, as the bilinear surface sees it:
        ``2 sigma^2 (1 - exp(-cell^2 / (4 rho^2))) / cell^2``.  A fit reads this much slope from the
        error alone, wherever the terrain has none.
        """
        rho = 0.5 * self.correlation_m
        h = self.cell_m
        return float(2.0 * self.sigma_m**2 * -np.expm1(-h * h / (4.0 * rho * rho)) / (h * h))


@dataclass(frozen=True)
class DemFix:
    ok: bool
    offset_m: np.ndarray          # t: move the estimated cloud by t to fit the DEM
    covariance: np.ndarray        # 3x3 of t
    J_attitude: np.ndarray        # M: t = dp + M dtheta (3x3)
    n_points: int
    rms_m: float
    reason: str = ""
    # the fix's spread over re-drawn DEM errors (see "Bootstrap"); already inside ``covariance``
    bootstrap_covariance: np.ndarray | None = None
    bootstrap_draws: int = 0


def _fail(why: str, n: int = 0) -> DemFix:
    nan3 = np.full(3, np.nan)
    return DemFix(False, nan3, np.full((3, 3), np.nan), np.full((3, 3), np.nan), n, float("nan"), why)


def translation_attitude_jacobian(J: np.ndarray, w: np.ndarray, lever_m: np.ndarray,
                                  normal: np.ndarray | None = None) -> np.ndarray:
    """``M`` of the module docstring: how the fitted translation answers an attitude error.

    ``J`` (n,k) residual rows whose first 3 columns are the translation's (more columns: other
    fitted parameters, such as the tilt), ``w`` (n,) weights, ``lever_m`` (n,3) points minus the
    body origin, ``normal`` the fit's (k,k) normal matrix (default ``J^T W J``; a prior adds to it).
    A global attitude error ``dtheta`` moves point i by ``dtheta x a_i``, which changes its
    residual by ``J_i[:3] . (dtheta x a_i) = (a_i x J_i[:3]) . dtheta``; the weighted least-squares
    fit absorbs ``normal^-1 sum w J_i (a_i x J_i[:3])^T dtheta``, of which M is the translation's rows.
    """
    A = np.einsum("n,ni,nj->ij", w, J, J) if normal is None else np.asarray(normal, float)
    Ja = np.cross(lever_m, J[:, :3])
    B = np.einsum("n,ni,nj->ij", w, J, Ja)
    return np.linalg.solve(A, B)[:3]


def match_cloud(points_scene_m: np.ndarray, body_position_m: np.ndarray, dem: DemGrid, sigma_xy_m: float,
                n_sigma: float = 3.0, max_points: int = 3000, max_grid: int = 25, iterations: int = 10,
                min_points: int = 100, min_inside_fraction: float = 0.7, huber_k: float = 1.5,
                tilt_sigma_rad: float = 0.0, bootstrap_draws: int = 0, bootstrap_points: int = 600,
                rng: np.random.Generator | None = None, min_search_correlations: float = 3.0,
                error_relief_margin: float = 4.0) -> DemFix:
    """Register a scene-frame cloud on the DEM (see the module docstring).

    ``tilt_sigma_rad`` > 0 also fits a tilt of the cloud about the body's horizontal axes, with
    that prior sigma (the filter's attitude sigma): see "Tilt" in the module docstring.
    ``bootstrap_draws`` > 0 repeats the fit on that many copies of the DEM with a fresh draw of its
    error (from ``rng``) and adds their spread to the covariance: see "Bootstrap"; each re-fit
    uses an evenly spaced ``bootstrap_points`` of the cloud (the spread is the DEM error's, which
    a thinner cloud sees the same; 3000 points made the fix 10 times slower, 600 and 1000 score alike).
    ``min_search_correlations``: the coarse search spans at least this many DEM-error correlation
    lengths either side. ``error_relief_margin``: see "Relief the DEM error makes" (module text)."""
    if not (np.isfinite(tilt_sigma_rad) and tilt_sigma_rad >= 0.0):
        raise ValueError(f"match_cloud: tilt_sigma_rad must be finite and >= 0, got {tilt_sigma_rad!r}")
    if int(bootstrap_draws) != bootstrap_draws or bootstrap_draws < 0:
        raise ValueError(f"match_cloud: bootstrap_draws must be an integer >= 0, got {bootstrap_draws!r}")
    if bootstrap_draws > 0 and rng is None:
        raise ValueError("match_cloud: bootstrap_draws > 0 needs rng (a numpy Generator)")
    pts = np.asarray(points_scene_m, float).reshape(-1, 3)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if len(pts) < min_points:
        return _fail(f"only {len(pts)} points", len(pts))
    if len(pts) > max_points:
        # evenly spaced subset: deterministic, covers the whole footprint
        pts = pts[np.linspace(0, len(pts) - 1, max_points).astype(np.int64)]
    n = len(pts)
    lever = pts - np.asarray(body_position_m, float).reshape(3)
    fit_tilt = float(tilt_sigma_rad) > 0.0
    # a tilt psi about the body moves point i's height by psi_x a_y - psi_y a_x (a: its lever)
    ramp = np.stack([lever[:, 1], -lever[:, 0]], axis=1)
    # points per independent DEM-error patch: they share one error, so they do not average it
    cells_g = np.unique(np.floor(pts[:, :2] / dem.correlation_m).astype(np.int64), axis=0)
    infl_g = max(1.0, n / max(len(cells_g), 1))
    # 1. coarse search, never narrower than min_search_correlations DEM-error lengths: a filter
    # that is already too sure of itself would otherwise hide the competing dips from the fit
    half = max(n_sigma * max(float(sigma_xy_m), 0.0), min_search_correlations * dem.correlation_m)
    keep = max(int(0.9 * n), 3)
    lam = dem.sigma_m**2 * infl_g / float(tilt_sigma_rad) ** 2 if fit_tilt else 0.0

    def search(cx: float, cy: float, half_m: float) -> dict:
        """Candidates on a square grid of offsets about (cx, cy): trimmed cost, height, tilt."""
        step_m = max(dem.cell_m, 2.0 * half_m / max(max_grid - 1, 1))
        kk = int(np.floor(half_m / step_m))
        offs = np.arange(-kk, kk + 1) * step_m
        gx, gy = np.meshgrid(cx + offs, cy + offs, indexing="ij")
        gx, gy = gx.ravel(), gy.ravel()
        z, _, _ = dem.sample(pts[None, :, 0] + gx[:, None], pts[None, :, 1] + gy[:, None])   # (m, n)
        inside = np.isfinite(z)
        frac = inside.mean(axis=1)
        e = np.where(inside, pts[None, :, 2] - z, np.nan)
        beta = None
        if fit_tilt:
            # height offset and tilt per candidate by ridge least squares
            X = np.column_stack([np.ones(n), ramp])
            W = inside.astype(float)
            A_cells = np.einsum("mn,ni,nj->mij", W, X, X) + np.diag([1e-9 * n, lam, lam])
            g_cells = np.einsum("mn,ni->mi", np.where(inside, e, 0.0), X)
            beta = np.linalg.solve(A_cells, g_cells[..., None])[..., 0]                      # (m, 3)
            dev = np.where(inside, (e - beta @ X.T) ** 2, np.inf)
            prior = lam * (beta[:, 1] ** 2 + beta[:, 2] ** 2)
            dz = beta[:, 0]
        else:
            dz = np.nanmedian(e, axis=1)
            dev = np.where(inside, (e - dz[:, None]) ** 2, np.inf)
            prior = 0.0
        # trimmed sum of squares (the worst 10 % of the residuals are blocks, edges, holes), each
        # candidate over the best 90 % of its own points on the DEM and scaled to ``keep`` points:
        # a cloud partly off the DEM must not make every candidate's sum infinite (the search
        # would then return its first cell, a corner of the window, as the fix)
        sse = np.where(frac >= min_inside_fraction, _trimmed_sse(dev, inside.sum(axis=1), keep) + prior, np.inf)
        return dict(ox=gx, oy=gy, sse=sse, dz=dz, beta=beta, frac=frac, step=step_m, side=2 * kk + 1,
                    b=int(np.argmin(sse)))

    coarse = search(0.0, 0.0, half)
    if coarse["frac"].max() < min_inside_fraction:
        return _fail(f"cloud leaves the DEM ({coarse['frac'].max():.0%} of the points inside)", n)
    grids = [coarse]
    if coarse["step"] > 2.0 * dem.cell_m:
        # a wide window (a poor estimate) is searched coarse first, then finely about its best
        cb = coarse["b"]
        grids.append(search(float(coarse["ox"][cb]), float(coarse["oy"][cb]),
                            max(1.5 * coarse["step"], min_search_correlations * dem.correlation_m)))
    g = grids[-1]
    ox, oy, sse, dz, beta, b, step = g["ox"], g["oy"], g["sse"], g["dz"], g["beta"], g["b"], g["step"]
    t = np.array([ox[b], oy[b], -dz[b]])
    # the fitted tilt is what the cloud has; the Gauss-Newton tilt is the correction applied to it
    psi = -beta[b, 1:] if fit_tilt else np.zeros(2)
    # grid posterior: the cost surface of a canyon is a long valley along its axis with several
    # dips; its spread (not the local curvature of one dip) is the horizontal uncertainty
    s2_grid = sse[b] / max(keep - 3, 1)
    logl = -(sse - sse[b]) / (2.0 * s2_grid * infl_g)
    wg = np.exp(np.where(np.isfinite(logl), logl, -np.inf))
    wg /= wg.sum()
    mean_g = np.array([wg @ ox, wg @ oy])
    d = np.stack([ox - mean_g[0], oy - mean_g[1]], axis=1)
    cov_grid = np.einsum("m,mi,mj->ij", wg, d, d) + np.eye(2) * step**2 / 12.0
    # 2. Gauss-Newton (Huber IRLS) on the translation, and the tilt if fitted
    # (the tilt as in the coarse search: it moves heights only, its horizontal share is the translation's)
    npar = 5 if fit_tilt else 3
    w = np.ones(n)
    Jt = np.zeros((n, npar))
    A = np.zeros((npar, npar))
    r = np.zeros(n)
    ok = np.zeros(n, bool)
    for _ in range(iterations):
        zs, gx, gy = dem.sample(pts[:, 0] + t[0], pts[:, 1] + t[1])
        ok = np.isfinite(zs)
        if ok.sum() < min_points:
            return _fail(f"only {int(ok.sum())} points on the DEM after the fit", n)
        J = np.stack([-np.where(ok, gx, 0.0), -np.where(ok, gy, 0.0), np.ones(n)], axis=1)
        Jt = np.concatenate([J, ramp], axis=1) if fit_tilt else J
        r = np.where(ok, pts[:, 2] + t[2] - zs, 0.0) + (ramp @ psi if fit_tilt else 0.0)
        scale = 1.4826 * float(np.median(np.abs(r[ok] - np.median(r[ok])))) + 1e-3
        a = np.abs(r) / (huber_k * scale)
        w = np.where(ok, np.where(a <= 1.0, 1.0, 1.0 / np.maximum(a, 1e-12)), 0.0)
        A = (Jt * w[:, None]).T @ Jt
        g = (Jt * w[:, None]).T @ r
        if fit_tilt:
            lam = scale**2 * infl_g / float(tilt_sigma_rad) ** 2
            A[3:, 3:] += lam * np.eye(2)
            g[3:] += lam * psi
        try:
            step_p = -np.linalg.solve(A + 1e-9 * np.trace(A) * np.eye(npar), g)
        except np.linalg.LinAlgError:
            return _fail("singular normal equations", n)
        t = t + step_p[:3]
        if fit_tilt:
            psi = psi + step_p[3:]
        if np.linalg.norm(step_p[:3]) < 1e-3:
            break
    # A is the normal matrix of the last iteration (its weights and rows are not updated after the step)
    dof = max(float(w.sum()) - npar, 1.0)
    s2 = float(np.sum(w * r**2) / dof)
    cells = np.unique(np.floor(pts[ok, :2] / dem.correlation_m).astype(np.int64), axis=0)
    inflation = max(1.0, float(ok.sum()) / max(len(cells), 1))
    try:
        Ainv = np.linalg.inv(A)
    except np.linalg.LinAlgError:
        return _fail("singular normal equations", n)
    cov = s2 * inflation * Ainv[:3, :3]
    cov = 0.5 * (cov + cov.T)
    # the horizontal information from the terrain's own relief only (module text, "Relief the DEM
    # error makes"); a direction the terrain does not constrain is known no better than the window
    cap = (half + dem.correlation_m) ** 2
    cov = _without_error_relief(cov, dem.error_gradient_variance * float(w.sum()) / (s2 * inflation),
                                1.0 + error_relief_margin / np.sqrt(max(len(cells), 1)), cap)
    spread = float(np.max(np.linalg.eigvalsh(cov_grid)))
    if spread > step**2 and spread > 4.0 * float(np.max(np.linalg.eigvalsh(cov[:2, :2]))):
        # several dips: report the grid posterior (mean and spread), the local fit is one of them
        t[:2] = mean_g
        t[2] = -float(dz[b])
        cov[:2, :2] = cov_grid
        cov[:2, 2] = cov[2, :2] = 0.0
    # the other dips of the coarse search, weighed by how far the DEM error's own energy could
    # lift one above the best (module text, "Competing dips")
    sigma_sse = 2.0 * infl_g * dem.sigma_m**2 * np.sqrt(max(len(cells_g), 1))
    for grid in grids:
        gb = grid["b"]
        dips, p_other = _competing_dips(grid["sse"], grid["side"], gb,
                                        np.stack([grid["ox"] - t[0], grid["oy"] - t[1]], axis=1), sigma_sse)
        if p_other > 0.0:
            cov[:2, :2] = _psd_max(cov[:2, :2], dips)
    # with the tilt in the fit, it absorbs its share of an attitude error
    Mth = translation_attitude_jacobian(Jt, w, lever, A)
    fix = DemFix(True, t, cov, Mth, int(ok.sum()), float(np.sqrt(s2)))
    if bootstrap_draws > 0:
        fix = _bootstrap(fix, pts, body_position_m, dem, int(bootstrap_draws), rng, half,
                         dict(sigma_xy_m=sigma_xy_m, n_sigma=n_sigma, max_points=bootstrap_points, max_grid=max_grid,
                              iterations=iterations, min_points=min_points,
                              min_inside_fraction=min_inside_fraction, huber_k=huber_k,
                              tilt_sigma_rad=tilt_sigma_rad))
    return fix


def _trimmed_sse(dev: np.ndarray, n_inside: np.ndarray, keep: int) -> np.ndarray:
    """Per row: the mean of the smallest 90 % of its ``n_inside`` finite squared residuals, times
    ``keep`` (rows with fewer than 3 points: inf)."""
    k = np.floor(0.9 * np.asarray(n_inside, float)).astype(np.int64)
    out = np.full(dev.shape[0], np.inf)
    for kk in np.unique(k[k >= 3]):          # rows share a few counts: one partition per count
        rows = np.flatnonzero(k == kk)
        part = np.partition(dev[rows], kk - 1, axis=1)[:, :kk]
        out[rows] = part.sum(axis=1) / kk * keep
    return out


def _psd_max(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """The smallest-change covariance at least as large as both ``A`` and ``B`` along every
    direction of ``B - A`` (``A`` plus the positive part of ``B - A``)."""
    w, V = np.linalg.eigh(0.5 * ((B - A) + (B - A).T))
    out = A + (V * np.maximum(w, 0.0)) @ V.T
    return 0.5 * (out + out.T)


def _competing_dips(sse: np.ndarray, side: int, best: int, offsets_m: np.ndarray,
                    sigma_sse: float) -> tuple[np.ndarray, float]:
    """``(spread, p_other)`` of the coarse search's local minima other than the best: each weighs
    ``exp(-(dSSE / sigma_sse)^2 / 2)``; ``spread`` (2x2, m^2) is their weighted second moment about
    the best offset (the best itself at weight 1), ``p_other`` their share of the weight."""
    grid = np.asarray(sse, float).reshape(side, side)
    finite = np.where(np.isfinite(grid), grid, np.inf)
    padded = np.pad(finite, 1, constant_values=np.inf)
    neigh = np.min(np.stack([padded[1 + di:1 + di + side, 1 + dj:1 + dj + side]
                             for di in (-1, 0, 1) for dj in (-1, 0, 1) if di or dj]), axis=0)
    is_min = (finite <= neigh) & np.isfinite(finite)
    idx = np.flatnonzero(is_min.ravel())
    idx = idx[idx != best]
    if idx.size == 0 or not (sigma_sse > 0):
        return np.zeros((2, 2)), 0.0
    z = (grid.ravel()[idx] - grid.ravel()[best]) / sigma_sse
    wts = np.exp(-0.5 * z * z)
    total = 1.0 + float(wts.sum())
    d = offsets_m[idx]
    return np.einsum("k,ki,kj->ij", wts, d, d) / total, float(wts.sum()) / total


def _without_error_relief(cov: np.ndarray, error_information: float, margin: float,
                          max_variance: float) -> np.ndarray:
    """``cov`` (3x3, translation) with the horizontal information the terrain really gives (module
    text, "Relief the DEM error makes"): per principal direction, of the fit's information ``I``
    the DEM error's slopes gave ``N = error_information`` (per m^2); the terrain's own is
    ``T = I - margin N`` and what it is worth beside the error's dips is ``T^2 / (T + N)``, kept
    at least ``1 / max_variance``. The height's correlation with the horizontal is carried along."""
    C = np.array(cov, float)
    Hh = 0.5 * (C[:2, :2] + C[:2, :2].T)
    try:
        L = np.linalg.cholesky(Hh)
    except np.linalg.LinAlgError:
        return C
    w, V = np.linalg.eigh(np.linalg.inv(Hh))
    terrain = np.maximum(w - margin * error_information, 0.0)
    info = np.maximum(terrain**2 / np.maximum(terrain + error_information, 1e-300), 1.0 / max_variance)
    H_new = (V / info) @ V.T
    H_new = 0.5 * (H_new + H_new.T)
    T = np.eye(3)
    T[:2, :2] = np.linalg.cholesky(H_new) @ np.linalg.inv(L)
    out = T @ C @ T.T
    return 0.5 * (out + out.T)


def _bootstrap(fix: DemFix, pts: np.ndarray, body_position_m, dem: DemGrid, draws: int,
               rng: np.random.Generator, half_m: float, fit_args: dict) -> DemFix:
    """The fit repeated on ``draws`` copies of the DEM window with a fresh error field each."""
    pad_m = half_m + 3.0 * dem.cell_m
    ny, nx = dem.heights_m.shape
    c0 = max(int(np.floor((pts[:, 0].min() - pad_m - dem.x0_m) / dem.cell_m)), 0)
    c1 = min(int(np.ceil((pts[:, 0].max() + pad_m - dem.x0_m) / dem.cell_m)) + 1, nx)
    r0 = max(int(np.floor((pts[:, 1].min() - pad_m - dem.y0_m) / dem.cell_m)), 0)
    r1 = min(int(np.ceil((pts[:, 1].max() + pad_m - dem.y0_m) / dem.cell_m)) + 1, ny)
    window = dem.heights_m[r0:r1, c0:c1]
    kernel_cells = 0.5 * dem.correlation_m / dem.cell_m
    offsets = []
    for _ in range(draws):
        noisy = window + correlated_error(rng, window.shape, dem.sigma_m, kernel_cells)
        d = DemGrid(noisy, dem.x0_m + c0 * dem.cell_m, dem.y0_m + r0 * dem.cell_m, dem.cell_m, dem.sigma_m,
                    dem.correlation_m)
        f = match_cloud(pts, body_position_m, d, **fit_args)
        if f.ok:
            offsets.append(f.offset_m - fix.offset_m)
    if len(offsets) < max(2, (draws + 1) // 2):
        return _fail(f"only {len(offsets)} of {draws} bootstrap fits converged", fix.n_points)
    dev = np.asarray(offsets)
    cov_b = dev.T @ dev / len(dev)
    cov = fix.covariance + cov_b
    return DemFix(True, fix.offset_m, 0.5 * (cov + cov.T), fix.J_attitude, fix.n_points, fix.rms_m,
                  bootstrap_covariance=cov_b, bootstrap_draws=len(dev))
