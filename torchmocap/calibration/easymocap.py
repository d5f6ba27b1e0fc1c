"""EasyMocap calibrations: ``intri.yml`` + ``extri.yml`` (OpenCV FileStorage YAML), read only.

Layout::

    intri.yml:  names: ["01", "02", ...]
                K_<cam>: 3x3 intrinsics        dist_<cam>: 1x5 (k1, k2, p1, p2, k3)
                optional H_<cam>, W_<cam>: image height and width
    extri.yml:  names: [...]
                R_<cam>: 3x1 Rodrigues (world-to-camera)
                Rot_<cam>: 3x3 world-to-camera rotation (preferred when present)
                T_<cam>: 3x1 translation, metres

EasyMocap does not store the image size in every version; when it is missing, the size is
assumed from the principal point (with a warning) and should be taken from the media.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..cameras import CameraRig
from ..errors import CalibrationError
from ._common import CameraRecord, as_array, as_dist, as_size, build_rig
from .opencv import guessed_size, node_strings, node_value, open_storage, rotation_from

INTRI = "intri.yml"
EXTRI = "extri.yml"


def easymocap_pair(path: str | Path) -> tuple[Path, Path]:
    """The (intri.yml, extri.yml) pair from either file or their folder."""
    path = Path(path)
    folder = path if path.is_dir() else path.parent
    intri, extri = folder / INTRI, folder / EXTRI
    for p in (intri, extri):
        if not p.is_file():
            raise CalibrationError(f"{p}: EasyMocap calibration needs both {INTRI} and {EXTRI} in {folder}")
    return intri, extri


def read_easymocap(path: str | Path) -> CameraRig:
    """Read an EasyMocap calibration given ``intri.yml``, ``extri.yml`` or their folder.

    Returns:
        a float64 :class:`CameraRig` in the order of ``intri.yml``'s ``names``.
    """
    intri_p, extri_p = easymocap_pair(path)
    intri, extri = open_storage(intri_p), open_storage(extri_p)
    warnings: list[str] = []
    try:
        names = node_strings(intri.getNode("names"))
        if not names:
            raise CalibrationError(f"{intri_p}: no 'names' sequence")
        ext_names = node_strings(extri.getNode("names"))
        if ext_names and set(ext_names) != set(names):
            missing = [n for n in names if n not in ext_names]
            if missing:
                raise CalibrationError(f"{extri_p}: no extrinsics for cameras {missing} listed in {intri_p}")
        records = []
        for name in names:
            wi, we = f"{intri_p}: camera {name!r}", f"{extri_p}: camera {name!r}"

            def iget(k: str, w: str = wi):
                return node_value(intri.getNode(f"{k}_{name}"), f"{k}_{name}", w)

            def eget(k: str, w: str = we):
                return node_value(extri.getNode(f"{k}_{name}"), f"{k}_{name}", w)

            K = iget("K")
            if K is None:
                raise CalibrationError(f"{wi}: missing 'K_{name}'")
            K = as_array(K, (3, 3), f"K_{name}", wi)
            dist = as_dist(iget("dist"), wi)
            rot, rvec = eget("Rot"), eget("R")
            if rot is not None:
                R = as_array(rot, (3, 3), f"Rot_{name}", we)
                if rvec is not None:
                    R2 = rotation_from(rvec, f"R_{name}", we)
                    if np.abs(R2 - R).max() > 1e-6:
                        warnings.append(f"{we}: Rot_{name} and R_{name} (Rodrigues) disagree; using Rot_{name}")
            elif rvec is not None:
                R = rotation_from(rvec, f"R_{name}", we)
            else:
                raise CalibrationError(f"{we}: missing 'Rot_{name}' or 'R_{name}'")
            t = eget("T")
            if t is None:
                raise CalibrationError(f"{we}: missing 'T_{name}'")
            t = as_array(t, (3,), f"T_{name}", we)
            W, H = iget("W"), iget("H")
            if W is not None and H is not None:
                size = as_size([np.asarray(W).reshape(-1)[0], np.asarray(H).reshape(-1)[0]], wi)
            else:
                size = guessed_size(K, wi, warnings)
            extra = {} if W is not None and H is not None else {"size_guessed": True}
            records.append(CameraRecord(name, K, R, t, dist, size, extra))
        return build_rig(records, f"{intri_p} + {EXTRI}", "easymocap", warnings, {"extri": str(extri_p)})
    finally:
        intri.release()
        extri.release()
