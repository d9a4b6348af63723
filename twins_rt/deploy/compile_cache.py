"""What ``torch.compile`` makes, saved per profile and card, so a deployment's first output
takes seconds, not a cold compile.

A compiled engine given a cache folder (``InferenceEngine(compile_cache=DIR)``, the
``--compile-cache DIR`` of ``infer`` and ``profile``) looks there, before its first call, for
the artefacts of its own key (:func:`cache_key`: the profile's model-shaping fields, the card,
torch, Triton, CUDA and Python); it loads them into inductor's caches
(``torch.compiler.load_cache_artifacts``: FX graphs, AOTAutograd, Triton kernels and autotune
results), so the compile of the first call finds its pieces instead of making them. After the
first call an engine that found none saves what this process compiled
(``torch.compiler.save_cache_artifacts``).

Files: ``<digest>.bin`` (the artefacts) and ``<digest>.json`` (the key, the bin's SHA-256 and
size), both written atomically; ``<digest>`` is the SHA-256 of the key, so a file is never
looked up for another card, torch or profile.

Decision D-45 (trust): a compile cache is compiled code, which torch runs as it loads it, so it
is trusted as the runtime's own code is. Only a folder the user names is read; the JSON's key
must equal this process's own field by field and the bin its SHA-256 (integrity, not
authenticity). A file that fails either is left alone, a warning names it, and the engine
compiles cold (a deployment still starts; nothing is loaded from it).
"""

from __future__ import annotations

import functools
import hashlib
import json
import platform
import sys
import warnings
from dataclasses import dataclass
from pathlib import Path

import torch

from twins_rt._files import write_bytes_atomic
from twins_rt.deploy.profile import DeployProfile

FORMAT = 1
#: the profile fields that change what is compiled (its name, device and the cache do not)
KEY_FIELDS = ("backbone", "geometry", "parsing", "num_classes", "size", "batch", "iters", "precision", "backends",
              "fused_lookup", "cuda_graph", "compile_freezing", "compile_regions", "channels_last", "kernels")


def _versions(device: torch.device) -> dict:
    try:
        import triton

        triton_version = triton.__version__
    except ImportError:
        triton_version = None
    card = torch.cuda.get_device_name(device) if device.type == "cuda" else f"cpu {platform.machine()}"
    cap = list(torch.cuda.get_device_capability(device)) if device.type == "cuda" else None
    return {"card": card, "capability": cap, "torch": torch.__version__, "triton": triton_version,
            "cuda": torch.version.cuda, "python": platform.python_version(), "twins_rt": runtime_digest()}


@functools.cache
def runtime_digest() -> str:
    """A digest of this runtime's Python sources. What a compiled artefact holds around the custom
    ops (their schemas, the layout inductor gives their inputs, the model's graph) comes from
    them, so an artefact another version compiled is not this one's, even with the same torch."""
    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        h.update(path.relative_to(root).as_posix().encode() + b"\0" + path.read_bytes() + b"\0")
    return h.hexdigest()[:16]


def cache_key(profile: DeployProfile, device: torch.device, *, model: dict | None = None) -> dict:
    """What a cache entry must match: the profile's compiled fields, ``model`` (extra
    architecture fields, e.g. a weights file's configuration), and the software and card."""
    fields = {k: getattr(profile, k) for k in KEY_FIELDS}
    fields["size"] = list(fields["size"])
    return {"format": FORMAT, "profile": fields, "model": dict(sorted((model or {}).items())), **_versions(device)}


def check_folder(folder: Path, *, label: str = "compile cache") -> None:
    """``ValueError`` naming ``folder`` (after ``label``: the flag that gave it) when it exists
    and is not a folder (before any work)."""
    if folder.exists() and not folder.is_dir():
        raise ValueError(f"{label} {folder}: exists and is not a folder; give a folder")


def digest(key: dict) -> str:
    return hashlib.sha256(json.dumps(key, sort_keys=True, default=str).encode()).hexdigest()[:32]


def check_entry(meta_path: Path, data_path: Path, key: dict) -> str:
    """Why the entry ``meta_path`` (its key, SHA-256 and size) with artefact ``data_path`` may not
    be loaded for ``key``; ``""`` when it may (decision D-45: key field by field, then the
    artefact's SHA-256)."""
    try:
        meta = json.loads(meta_path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        return f"unreadable ({type(exc).__name__}: {exc})"
    if not isinstance(meta, dict) or not isinstance(meta.get("key"), dict):
        return "no key in it"
    theirs = json.loads(json.dumps(meta["key"], default=str))
    ours = json.loads(json.dumps(key, default=str))
    differ = sorted(k for k in ours.keys() | theirs.keys() if ours.get(k) != theirs.get(k))
    if differ:
        return f"made for another setup ({', '.join(f'{k}: {theirs.get(k)!r}, here {ours.get(k)!r}' for k in differ)})"
    if not data_path.exists():
        return f"its artefacts {data_path.name} are missing"
    if data_path.stat().st_size != meta.get("size") or sha256_file(data_path) != meta.get("sha256"):
        return f"{data_path.name} does not match its SHA-256 (changed or cut short)"
    return ""


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def write_meta(meta_path: Path, key: dict, data_path: Path) -> None:
    """The entry's JSON: ``key``, the artefact's SHA-256 and size (written atomically)."""
    meta = {"key": key, "sha256": sha256_file(data_path), "size": data_path.stat().st_size,
            "made_by": f"twins_rt on python {sys.version.split()[0]}"}
    write_bytes_atomic(meta_path, (json.dumps(meta, indent=1, default=str) + "\n").encode())


@dataclass
class CompileCache:
    """One engine's entry in a cache folder (see the module docstring)."""

    folder: Path
    key: dict

    def __post_init__(self) -> None:
        check_folder(self.folder)

    @property
    def stem(self) -> Path:
        return self.folder / digest(self.key)

    def restore(self) -> bool:
        """Load the entry's artefacts into inductor's caches; ``False`` (with a warning when a
        file is there but refused) when there is nothing to load."""
        meta_path, bin_path = self.stem.with_suffix(".json"), self.stem.with_suffix(".bin")
        if not meta_path.exists():
            return False
        problem = self._check(meta_path, bin_path)
        if problem:
            warnings.warn(f"compile cache {meta_path}: {problem}; not loaded, compiling afresh", stacklevel=2)
            return False
        torch.compiler.load_cache_artifacts(bin_path.read_bytes())
        return True

    def _check(self, meta_path: Path, bin_path: Path) -> str:
        return check_entry(meta_path, bin_path, self.key)

    def save(self) -> Path | None:
        """Write what this process compiled (``None`` when torch has nothing to save)."""
        saved = torch.compiler.save_cache_artifacts()
        if saved is None:
            return None
        data, _info = saved
        self.folder.mkdir(parents=True, exist_ok=True)
        write_bytes_atomic(self.stem.with_suffix(".bin"), data)
        write_meta(self.stem.with_suffix(".json"), self.key, self.stem.with_suffix(".bin"))
        return self.stem.with_suffix(".bin")
