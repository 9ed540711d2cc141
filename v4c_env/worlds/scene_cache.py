"""A persistent on-disk cache of synthetic scenes, keyed by the generator, the world config and the seed.

A synthetic scene is a pure function of (split, index, SyntheticWorldConfig) and of the generator's
code, so a scene generated once can be read back instead of generated again: a default scene loads
in about 7 ms of CPU against about 65 ms to generate it. The key hashes the config, the split and
index, the numpy version (whose random streams the generator draws) and the source files of the
generator, so that editing the generator or the config never serves a stale scene.

Location: `$V4C_CACHE` if set (`off` disables the cache), else `$XDG_CACHE_HOME/v4c` or `~/.cache/v4c`;
scenes go under `synthetic/`. Entries are compressed `.npz` files (no pickles), written to a
temporary file and renamed, so a reader never sees half an entry; an entry that cannot be read is
regenerated, with a warning, and rewritten. A cache directory that cannot be written only costs the
speed-up (one warning).
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import tempfile
import warnings
import zipfile
from functools import lru_cache
from pathlib import Path

import numpy as np

from v4c_env.scene import Polylines, Scene, SceneMap

FORMAT_VERSION = 1
# Modules whose code decides a synthetic scene.
GENERATOR_MODULES = (
    "v4c_env.geometry",
    "v4c_env.scene",
    "v4c_env.taxonomy",
    "v4c_env.worlds.city",
    "v4c_env.worlds.lidar",
    "v4c_env.worlds.synthetic",
    "v4c_env.worlds.traffic",
)


def cache_dir() -> Path | None:
    """The cache's root directory, or None when `V4C_CACHE=off`."""
    value = os.environ.get("V4C_CACHE")
    if value is not None:
        return None if value.strip().lower() in ("off", "0", "none", "") else Path(value).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "v4c"


@lru_cache(maxsize=1)
def generator_fingerprint() -> str:
    """SHA-256 of the generator's source files and the numpy version (computed once per process)."""
    import importlib

    h = hashlib.sha256(f"format {FORMAT_VERSION} numpy {np.__version__}".encode())
    for name in GENERATOR_MODULES:
        h.update(name.encode())
        h.update(Path(importlib.import_module(name).__file__).read_bytes())
    return h.hexdigest()


def scene_key(split: str, index: int, config) -> str:
    """The cache key of synthetic scene `index` of `split` under `config` (a SyntheticWorldConfig)."""
    fields = sorted(dataclasses.asdict(config).items())
    text = f"{generator_fingerprint()}|{split}|{int(index)}|{fields!r}"
    return hashlib.sha256(text.encode()).hexdigest()


def cached_scene(split: str, index: int, config, generate) -> Scene:
    """Synthetic scene `index` of `split`: read from the cache, or `generate(split, index, config)`
    and stored. Without a cache directory, just generated."""
    root = cache_dir()
    if root is None:
        return generate(split, index, config)
    path = root / "synthetic" / f"{split}-{int(index):05d}-{scene_key(split, index, config)[:24]}.npz"
    if path.exists():
        try:
            return load_scene(path)
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as error:
            warnings.warn(f"scene cache: unreadable entry {path} ({error}); regenerating it", stacklevel=2)
    scene = generate(split, index, config)
    try:
        save_scene(path, scene)
    except OSError as error:
        _warn_unwritable(str(root), str(error))
    return scene


@lru_cache(maxsize=8)
def _warn_unwritable(root: str, error: str) -> None:
    warnings.warn(f"scene cache: cannot write under {root} ({error}); scenes are not cached", stacklevel=3)


def scene_arrays(scene: Scene) -> dict[str, np.ndarray]:
    """A Scene as flat named arrays ("map/lanes/points", ...), strings as unicode arrays."""
    out: dict[str, np.ndarray] = {}
    for f in dataclasses.fields(Scene):
        value = getattr(scene, f.name)
        if isinstance(value, SceneMap):
            for mf in dataclasses.fields(SceneMap):
                part = getattr(value, mf.name)
                if isinstance(part, Polylines):
                    for pf in ("points", "mask", "kind"):
                        out[f"map/{mf.name}/{pf}"] = getattr(part, pf)
                else:
                    out[f"map/{mf.name}"] = part
        elif f.name == "track_ids":
            out[f.name] = value.astype(str)
        else:
            out[f.name] = np.asarray(value)
    return out


def scene_from_arrays(arrays) -> Scene:
    """The inverse of `scene_arrays`; the Scene validates itself."""
    parts = {}
    for mf in dataclasses.fields(SceneMap):
        if f"map/{mf.name}/points" in arrays:
            parts[mf.name] = Polylines(*(arrays[f"map/{mf.name}/{pf}"] for pf in ("points", "mask", "kind")))
        else:
            parts[mf.name] = arrays[f"map/{mf.name}"]
    values = {}
    for f in dataclasses.fields(Scene):
        if f.name == "map":
            values[f.name] = SceneMap(**parts)
        elif f.name in ("scene_id", "city"):
            values[f.name] = str(arrays[f.name])
        elif f.name == "track_ids":
            values[f.name] = arrays[f.name].astype(object)
        else:
            values[f.name] = arrays[f.name]
    return Scene(**values)


def save_scene(path: Path, scene: Scene) -> None:
    """Write `scene` to `path` atomically (temporary file in the same directory, then a rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}-", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as file:
            np.savez_compressed(file, **scene_arrays(scene))
            file.flush()
            os.fsync(file.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def load_scene(path: Path) -> Scene:
    """Read a scene written by `save_scene`; ValueError (or an OSError) when the file is damaged."""
    with np.load(path, allow_pickle=False) as data:
        return scene_from_arrays({name: data[name] for name in data.files})
