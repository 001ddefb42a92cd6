"""Checks of BOP19 pose results before scoring, as the BOP toolkit's result check does: finite values,
R a rotation, known object ids, t in millimetres. Rows are numbered as CSV lines (header = line 1).

Errors (InputError naming the rows): NaN/inf in R, t or score; R not orthonormal or with
determinant -1 (scaled, all ones, a reflection); an object id without a model; translations that
look like metres. Warning: estimates for scenes/images that are not targets (they are ignored).
"""

from __future__ import annotations

import warnings

import numpy as np

from ..errors import InputError, name_list

__all__ = ["check_result_rows", "ORTHO_TOL", "METRES_MEDIAN_MM"]

ORTHO_TOL = 1e-3  # max |R^T R - I| (the CSV stores R with ~7 significant digits)
METRES_MEDIAN_MM = 10.0  # a median |t| below 10 mm: t was written in metres


def _lines(idx) -> str:
    return "line" + ("s " if len(idx) > 1 else " ") + name_list([int(i) + 2 for i in idx])


def check_result_rows(rows: list[dict], object_ids=None, target_images=None, where: str = "results") -> None:
    """Raise InputError for unusable rows (see module doc); warn about non-target scenes/images.

    ``rows`` as `read_bop_results_csv` gives them (R (3,3), t (3,) metres); ``object_ids`` the
    dataset's objects; ``target_images`` its (scene_id, im_id) targets."""
    if not rows:
        return
    R = np.stack([np.asarray(r["R"], np.float64).reshape(3, 3) for r in rows])
    t_mm = np.stack([np.asarray(r["t"], np.float64).reshape(3) for r in rows]) * 1000.0
    score = np.array([float(r["score"]) for r in rows])
    bad: np.ndarray | list[int]
    bad = np.nonzero(~(np.isfinite(R).all((1, 2)) & np.isfinite(t_mm).all(1) & np.isfinite(score)))[0]
    if len(bad):
        raise InputError(f"{where}: {_lines(bad)} have NaN or infinite values in R, t or score; fix or drop them")
    ortho = np.abs(np.einsum("nji,njk->nik", R, R) - np.eye(3)).max((1, 2))
    det = np.linalg.det(R)
    bad = np.nonzero((ortho > ORTHO_TOL) | (det < 0))[0]
    if len(bad):
        kind = "a reflection (det -1)" if (det[bad] < 0).all() else "not orthonormal (scaled or not a rotation)"
        raise InputError(f"{where}: R of {_lines(bad)} is {kind}; write the 3x3 rotation, row-major")
    if object_ids is not None:
        known = set(int(o) for o in object_ids)
        bad = [i for i, r in enumerate(rows) if int(r["obj_id"]) not in known]
        if bad:
            ids = sorted({int(rows[i]["obj_id"]) for i in bad})
            raise InputError(
                f"{where}: {_lines(bad)} have object ids {name_list(ids)} that the dataset has no "
                f"model for (objects: {name_list(sorted(known))})"
            )
    norms = np.linalg.norm(t_mm, axis=1)
    if np.median(norms) < METRES_MEDIAN_MM:
        raise InputError(
            f"{where}: the median |t| is {np.median(norms):.3g} mm, so t looks like metres; the BOP19 "
            "CSV stores t in millimetres: multiply t by 1000"
        )
    if target_images is not None:
        targets = set((int(s), int(i)) for s, i in target_images)
        bad = [i for i, r in enumerate(rows) if (int(r["scene_id"]), int(r["im_id"])) not in targets]
        if bad:
            warnings.warn(
                f"{where}: {_lines(bad)} are for scene/image ids that are not targets of the split "
                "(ignored when scoring); check the scene and image ids",
                UserWarning,
                stacklevel=2,
            )
