"""Scene files: the inputs of a registration in TOML, for ``liverreg --scene FILE``.

A scene holds the long options of the command line as keys (``-`` or ``_``),
for example::

    mesh = "liver.msh"
    fixed = "fixed"                      # a gmsh group, tag:N, a file or a selector
    loaded = "ball:0.02,0.1,0,0.02"
    matching = "matching"
    cloud = "clouds/pc10.txt"            # register
    targets = "tumour.txt"               # register: points inside, and their truth
    targets_true = "tumour_true.txt"
    clouds = ["clouds/pc01.txt", "clouds/pc02.txt"]   # track
    material = "linear"
    young = 4500.0                       # Pa
    poisson = 0.45
    control = "l2"
    max_traction = 500.0
    units = "mm"
    petsc_options = "-pc_factor_mat_solver_type superlu_dist"

Relative paths are taken from the scene file's folder. A key the command does
not know is an error naming it; options given on the command line win.
"""

from __future__ import annotations

import os
import tomllib
from pathlib import Path

#: key -> accepted Python types (TOML values)
KEYS: dict[str, tuple[type, ...]] = {
    "mesh": (str,), "fixed": (str, int), "loaded": (str, int), "matching": (str, int),
    "cloud": (str,), "clouds": (list,), "truth": (str,), "material": (str,),
    "young": (int, float), "poisson": (int, float), "control": (str,),
    "max_traction": (int, float), "rigid": (str,), "max_iter": (int,),
    "gtol_rel": (int, float), "loss": (str,), "trim": (int, float),
    "huber_delta": (int, float), "petsc_options": (str,), "units": (str,), "mesh_units": (str,),
    "out": (str,), "force": (bool,), "png": (bool,), "quiet": (bool,), "verbose": (bool,),
    "noise": (str, int, float), "targets": (str,), "targets_true": (str,),
    "springs": (str, int, float), "scale_start": (bool,),
}
#: keys whose values are paths (resolved from the scene's folder)
PATH_KEYS = {"mesh", "cloud", "clouds", "truth", "out", "targets", "targets_true"}
#: keys that may be a path or something else (a group name, a selector, ``icp``)
MAYBE_PATH_KEYS = {"fixed", "loaded", "matching", "rigid"}


class SceneError(ValueError):
    """A scene file that cannot be used."""


def load_scene(path: str | os.PathLike, allowed: set[str] | None = None) -> dict:
    """Read a scene file into option name -> value (paths made absolute).

    Args:
        allowed: the keys the command takes (default: all of `KEYS`).

    Raises:
        SceneError: unreadable TOML, an unknown key, or a value of the wrong type.
    """
    path = Path(path)
    if not path.is_file():
        raise SceneError(f"scene file not found: {path}")
    try:
        with open(path, "rb") as f:
            raw = tomllib.load(f)
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise SceneError(f"{path}: not valid TOML ({e})") from None
    allowed = set(KEYS) if allowed is None else allowed
    scene, unknown = {}, []
    for key, value in raw.items():
        k = key.replace("-", "_")
        if k not in allowed:
            unknown.append(key)
            continue
        types = KEYS[k]
        if isinstance(value, bool) and bool not in types or not isinstance(value, types):
            want = " or ".join(t.__name__ for t in types)
            raise SceneError(f"{path}: {key} must be a {want}, got {value!r}")
        scene[k] = value
    if unknown:
        raise SceneError(f"{path}: unknown key{'s' if len(unknown) > 1 else ''} "
                         f"{', '.join(map(repr, unknown))}; known: {', '.join(sorted(allowed))}")
    base = path.parent
    for k in PATH_KEYS & scene.keys():
        if k == "clouds":
            if not all(isinstance(p, str) for p in scene[k]):
                raise SceneError(f"{path}: clouds must be a list of paths")
            scene[k] = [str(base / p) for p in scene[k]]
        else:
            scene[k] = str(base / scene[k])
    for k in MAYBE_PATH_KEYS & scene.keys():
        v = scene[k]
        if isinstance(v, str) and (base / v).is_file():
            scene[k] = str(base / v)
    return scene


__all__ = ["KEYS", "SceneError", "load_scene"]
