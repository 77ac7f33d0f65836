"""Least-squares rigid fits of point sets (Kabsch/Umeyama), and the nearest rotation to a matrix.

:func:`fit_rigid` is the one weighted solution, vectorised over leading axes, with a single-set path for the
two-step iteration's many small fits. Two faster forms serve the LMS search over thousands of minimal subsets:
:func:`fit_rigid_batch` (unweighted, many small sets) and :func:`fit_rigid_triples` (closed form for point
triples); tests check both against :func:`fit_rigid`.

References
----------
S. Umeyama, "Least-squares estimation of transformation parameters between two point patterns", IEEE Trans.
PAMI 13(4):376-380, 1991.
K. S. Arun, T. S. Huang and S. D. Blostein, "Least-squares fitting of two 3-D point sets", IEEE Trans. PAMI
9(5):698-700, 1987.
"""

from __future__ import annotations

import numpy as np

from mvcap.geometry.errors import GeometryError

__all__ = [
    "COLLINEAR_RTOL",
    "fit_rigid",
    "fit_rigid_batch",
    "fit_rigid_triples",
    "fit_similarity",
    "nearest_rotation",
    "observation_weights",
]


def observation_weights(observed: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Per-keypoint weights with unobserved keypoints set to zero.

    Parameters
    ----------
    observed : array, shape (..., N, 3)
        Observed points; a row with any non-finite coordinate is unobserved.
    weights : array, shape (..., N), optional
        Non-negative weights (broadcast against ``observed``); all ones by default. NaN counts as 0.

    Returns
    -------
    weights : array, shape (..., N)
        Float weights, 0 wherever the observation or the given weight is not finite.

    Raises
    ------
    GeometryError
        A weight is negative (a negative weight would reward moving away from the observation).
    """
    observed = np.asarray(observed, dtype=np.float64)
    if observed.ndim < 2 or observed.shape[-1] != 3:
        raise GeometryError(f"observed points must have shape (..., N, 3), got {observed.shape}")
    finite = np.all(np.isfinite(observed), axis=-1)
    if weights is None:
        return finite.astype(np.float64)
    weights = np.asarray(weights, dtype=np.float64)
    if np.any(weights < 0):
        raise GeometryError("weights must be non-negative")
    return np.where(finite & np.isfinite(weights), weights, 0.0)


#: A weighted model point set whose second-largest scatter eigenvalue is at most this fraction of the
#: largest (second singular value below 1e-6 of the first) is treated as collinear: the rotation about
#: its line is then undetermined.
COLLINEAR_RTOL = 1e-12


def fit_rigid(
    model: np.ndarray, observed: np.ndarray, weights: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Weighted least-squares rigid transform ``observed ~ R model + T``, vectorised over leading axes.

    Minimises ``sum_i w_i || R m_i + T - y_i ||^2`` over rotations ``R`` (det +1) and translations
    ``T``: with weighted centroids ``m_bar, y_bar`` and the cross-covariance
    ``H = sum_i w_i (m_i - m_bar)(y_i - y_bar)^T = U S V^T``, the optimum is
    ``R = V diag(1, 1, d) U^T`` with ``d = sign(det(V U^T))`` and ``T = y_bar - R m_bar``.

    Parameters
    ----------
    model : array, shape (..., N, 3)
        Points in the model frame (broadcast against ``observed``).
    observed : array, shape (..., N, 3)
        Corresponding observed points.
    weights : array, shape (..., N), optional
        Non-negative weights; all ones by default. Rows with weight 0 or NaN, or with a non-finite
        model or observed point, are ignored.

    Returns
    -------
    rotation : array, shape (..., 3, 3)
        Proper rotation ``R`` (det +1), even when a reflection would fit better.
    translation : array, shape (..., 3)
        ``T``, in the units of the points.
        Both are NaN for a point set with fewer than 3 usable points or whose usable model points are
        collinear (see :data:`COLLINEAR_RTOL`).

    Raises
    ------
    GeometryError
        Shapes do not match or a weight is negative.

    References
    ----------
    S. Umeyama, "Least-squares estimation of transformation parameters between two point patterns",
    IEEE Trans. PAMI 13(4):376-380, 1991 (the sign correction ``d``).
    K. S. Arun, T. S. Huang and S. D. Blostein, "Least-squares fitting of two 3-D point sets", IEEE
    Trans. PAMI 9(5):698-700, 1987.

    Examples
    --------
    >>> c, s = np.cos(0.5), np.sin(0.5)
    >>> rotation = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])  # 0.5 rad about z
    >>> model = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.0, 0.1, 0.0], [0.0, 0.0, 0.1]])
    >>> observed = model @ rotation.T + [0.5, -0.2, 1.0]
    >>> R, T = fit_rigid(model, observed)
    >>> bool(np.allclose(R, rotation)), bool(np.allclose(T, [0.5, -0.2, 1.0]))
    (True, True)
    >>> fit_rigid(model[:2], observed[:2])[1]  # two points do not fix a rotation
    array([nan, nan, nan])
    """
    # Long: mostly the docstring; the body is one vectorised Kabsch/Umeyama solution.
    model = np.asarray(model, dtype=np.float64)
    observed = np.asarray(observed, dtype=np.float64)
    if model.ndim < 2 or model.shape[-1] != 3 or observed.ndim < 2 or observed.shape[-1] != 3:
        raise GeometryError(f"point sets must have shape (..., N, 3), got {model.shape} and {observed.shape}")
    if model.ndim == 2 and model.shape == observed.shape:
        return _fit_rigid_one(model, observed, weights)
    try:
        shape = np.broadcast_shapes(model.shape, observed.shape)
    except ValueError as exc:
        raise GeometryError(f"model points {model.shape} and observed points {observed.shape} do not match") from exc
    finite = np.all(np.isfinite(model), axis=-1)
    weights = observation_weights(observed, weights) * finite
    weights = np.broadcast_to(weights, shape[:-1])
    model = np.where(weights[..., None] > 0, model, 0.0)
    observed = np.where(weights[..., None] > 0, observed, 0.0)

    total = weights.sum(axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        normalised = np.where(total[..., None] > 0, weights / total[..., None], 0.0)
    model_centroid = np.einsum("...n,...nc->...c", normalised, model)
    observed_centroid = np.einsum("...n,...nc->...c", normalised, observed)
    model_centred = model - model_centroid[..., None, :]
    observed_centred = observed - observed_centroid[..., None, :]
    cross = np.einsum("...n,...ni,...nj->...ij", normalised, model_centred, observed_centred)
    scatter = np.einsum("...n,...ni,...nj->...ij", normalised, model_centred, model_centred)

    eigenvalues = np.linalg.eigvalsh(scatter)  # ascending
    degenerate = (np.count_nonzero(weights > 0, axis=-1) < 3) | (
        eigenvalues[..., 1] <= COLLINEAR_RTOL * eigenvalues[..., 2]
    )

    u, _, vt = np.linalg.svd(cross)
    v = np.swapaxes(vt, -1, -2)
    sign = np.sign(np.linalg.det(v) * np.linalg.det(u))
    # det(V U^T) is +-1 for orthogonal factors; a zero can only come from a degenerate set.
    correction = np.ones(sign.shape + (3,))
    correction[..., 2] = np.where(sign < 0, -1.0, 1.0)
    rotation = np.einsum("...ij,...j,...kj->...ik", v, correction, u)
    translation = observed_centroid - np.einsum("...ij,...j->...i", rotation, model_centroid)
    rotation = np.where(degenerate[..., None, None], np.nan, rotation)
    translation = np.where(degenerate[..., None], np.nan, translation)
    return rotation, translation


def _fit_rigid_one(model: np.ndarray, observed: np.ndarray, weights: np.ndarray | None
                   ) -> tuple[np.ndarray, np.ndarray]:
    """:func:`fit_rigid` for one point set (N, 3): the same result, without the broadcasting machinery.

    The two-step iteration fits one frame's pose several times per round, where numpy's per-call overhead on
    the vectorised path is most of the cost.
    """
    usable = np.all(np.isfinite(model), axis=1) & np.all(np.isfinite(observed), axis=1)
    w = np.ones(len(model)) if weights is None else np.asarray(weights, dtype=np.float64)
    if w.shape != (len(model),):
        raise GeometryError(f"weights must have shape ({len(model)},), got {w.shape}")
    if np.any(w < 0):
        raise GeometryError("weights must be non-negative")
    usable &= np.isfinite(w) & (w > 0)
    nan = np.full((3, 3), np.nan), np.full(3, np.nan)
    if np.count_nonzero(usable) < 3:
        return nan
    w = w[usable] / w[usable].sum()
    m, y = model[usable], observed[usable]
    m_bar, y_bar = w @ m, w @ y
    m_centred = m - m_bar
    weighted = m_centred * w[:, None]
    scatter = weighted.T @ m_centred
    eigenvalues = np.linalg.eigvalsh(scatter)
    if eigenvalues[1] <= COLLINEAR_RTOL * eigenvalues[2]:
        return nan
    u, _, vt = np.linalg.svd(weighted.T @ (y - y_bar))
    correction = np.array([1.0, 1.0, -1.0 if np.linalg.det(u) * np.linalg.det(vt) < 0 else 1.0])
    rotation = (vt.T * correction) @ u.T
    return rotation, y_bar - rotation @ m_bar


def fit_rigid_batch(model: np.ndarray, observed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unweighted Kabsch/Umeyama fits of many small sets at once: (S, p, 3) x 2 -> R (S, 3, 3), T (S, 3)."""
    model_centroid = model.mean(axis=1)
    observed_centroid = observed.mean(axis=1)
    cross = np.einsum("sni,snj->sij", model - model_centroid[:, None], observed - observed_centroid[:, None])
    u, _, vt = np.linalg.svd(cross)
    # R = V diag(1, 1, d) U^T with d = det(V U^T): flipping the last row of V^T flips V's last column.
    reflect = np.linalg.det(u) * np.linalg.det(vt) < 0
    vt[reflect, 2, :] *= -1.0
    rotation = np.einsum("sji,skj->sik", vt, u)
    translation = observed_centroid - np.einsum("sij,sj->si", rotation, model_centroid)
    return rotation, translation


def _cross_first(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product over axis 0 of component-first arrays, (3, ...) x (3, ...)."""
    return np.stack([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def fit_rigid_triples(model: np.ndarray, observed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Closed-form least-squares proper rotation and translation for many point triples at once.

    Three points are coplanar, so the Kabsch/Umeyama optimum maps the model triangle's normal to the observed
    one's (the orientation-preserving choice that the sign correction ``d`` makes) and is a 2D Procrustes
    rotation within the plane: in frames ``F_m, F_o`` built on each triangle (first side, in-plane
    perpendicular, normal), with in-plane centred coordinates ``p_i`` and ``q_i``,
    ``R = F_o Rz(phi) F_m^T`` with ``phi = atan2(sum p_i x q_i, sum p_i . q_i)``. This equals the SVD solution
    (:func:`fit_rigid`) to rounding and is several times faster than NumPy's per-matrix LAPACK SVD of 3x3s.

    Parameters
    ----------
    model, observed : array, shape (S, 3, 3)
        Triples of points (subset, point, xyz).

    Returns
    -------
    rotation : array, shape (3, 3, S)
        ``R[:, :, s]`` is subset ``s``'s rotation (subset axis last: every operation runs over contiguous
        length-S rows, which is what makes this fast).
    translation : array, shape (3, S)
        NaN for a collinear triple.
    """
    # (triangle: model/observed, point, component, subset)
    points = np.ascontiguousarray(np.stack([model, observed]).transpose(0, 2, 3, 1))
    centroid = points.mean(axis=1)  # (2, 3, S)
    first = (points[:, 1] - points[:, 0]).transpose(1, 0, 2)  # (3, 2, S)
    normal = _cross_first(first, (points[:, 2] - points[:, 0]).transpose(1, 0, 2))
    with np.errstate(divide="ignore", invalid="ignore"):
        first = first / np.sqrt(first[0] ** 2 + first[1] ** 2 + first[2] ** 2)
        normal = normal / np.sqrt(normal[0] ** 2 + normal[1] ** 2 + normal[2] ** 2)
    second = _cross_first(normal, first)
    centred = points - centroid[:, None]  # (2, 3 points, 3 components, S)
    along_first = np.einsum("tpcs,cts->tps", centred, first)
    along_second = np.einsum("tpcs,cts->tps", centred, second)
    angle = np.arctan2(
        np.sum(along_first[0] * along_second[1] - along_second[0] * along_first[1], axis=0),
        np.sum(along_first[0] * along_first[1] + along_second[0] * along_second[1], axis=0),
    )
    cosine, sine = np.cos(angle), np.sin(angle)
    # Columns of F_o Rz(phi), times the rows of F_m^T.
    turned_first = cosine * first[:, 1] + sine * second[:, 1]
    turned_second = cosine * second[:, 1] - sine * first[:, 1]
    rotation = (
        turned_first[:, None] * first[None, :, 0]
        + turned_second[:, None] * second[None, :, 0]
        + normal[:, None, 1] * normal[None, :, 0]
    )
    translation = centroid[1] - np.einsum("iks,ks->is", rotation, centroid[0])
    return rotation, translation


def nearest_rotation(matrix: np.ndarray) -> np.ndarray:
    """Nearest rotation (Frobenius norm) to a 3x3 matrix: the chordal L2 mean when given a sum.

    Examples
    --------
    >>> nearest_rotation(np.diag([2.0, 2.0, 2.0]))
    array([[1., 0., 0.],
           [0., 1., 0.],
           [0., 0., 1.]])
    """
    u, _, vt = np.linalg.svd(matrix)
    fix = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
    return u @ fix @ vt


def fit_similarity(source: np.ndarray, target: np.ndarray) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """Least-squares similarity transform ``target ~ s R source + t`` of one point set (Umeyama).

    Minimises ``sum_i || s R x_i + t - y_i ||^2`` over scales ``s``, rotations ``R`` (det +1) and translations
    ``t``: with centroids ``x_bar, y_bar`` and ``Sigma = (1/N) sum_i (y_i - y_bar)(x_i - x_bar)^T = U D V^T``, the
    optimum is ``R = U S V^T`` with ``S = diag(1, 1, sign(det U det V))``, ``s = tr(D S) / sigma_x^2`` (``sigma_x^2``
    the mean squared distance of the ``x_i`` from ``x_bar``) and ``t = y_bar - s R x_bar``.

    Parameters
    ----------
    source : array, shape (N, 3)
        Points to map (e.g. a model in its own units); not all on one line.
    target : array, shape (N, 3)
        Corresponding points.

    Returns
    -------
    scale : float
        ``s``.
    rotation : array, shape (3, 3)
        ``R``, a proper rotation even when a reflection would fit better.
    translation : array, shape (3,)
        ``t``.
    residuals : array, shape (N,)
        Distances ``|| s R (x_i - x_bar) + y_bar - y_i ||`` of the targets from the mapped source points.

    Notes
    -----
    Unweighted and for finite points only (no NaN handling, unlike :func:`fit_rigid`). The residuals are
    computed from the centred points, as the metric check of :mod:`mvcap.calibration.metric` always has.

    References
    ----------
    S. Umeyama, "Least-squares estimation of transformation parameters between two point patterns", IEEE Trans.
    PAMI 13(4):376-380, 1991 (equations 40-42).
    """
    source_mean, target_mean = source.mean(axis=0), target.mean(axis=0)
    centred_source, centred_target = source - source_mean, target - target_mean
    u, singular, vt = np.linalg.svd(centred_target.T @ centred_source / len(source))
    signs = np.array([1.0, 1.0, np.sign(np.linalg.det(u) * np.linalg.det(vt))])
    rotation = u @ np.diag(signs) @ vt
    scale = float(np.sum(singular * signs) / np.mean(np.sum(centred_source**2, axis=1)))
    fitted = scale * centred_source @ rotation.T + target_mean
    translation = target_mean - scale * rotation @ source_mean
    return scale, rotation, translation, np.linalg.norm(fitted - target, axis=1)
