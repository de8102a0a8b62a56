"""Where egovip keeps what it builds: one cache folder, never the working directory.

``EGOVIP_CACHE`` sets it. Otherwise, in a source checkout it is ``<checkout>/build/cache``
(ignored by git); for an installed package ``~/.cache/egovip``.
"""

from __future__ import annotations

import os
from pathlib import Path


def cache_dir() -> Path:
    env = os.environ.get("EGOVIP_CACHE")
    if env:
        return Path(env)
    checkout = Path(__file__).resolve().parents[2]
    if (checkout / "pyproject.toml").exists() and (checkout / "src" / "egovip").is_dir():
        return checkout / "build" / "cache"
    return Path.home() / ".cache" / "egovip"


def shared_data_dir() -> Path | None:
    """The Bandai BVH folder (``../shared/data/bandai_bvh`` beside the checkout), if present.
    ``EGOVIP_BANDAI`` overrides it."""
    env = os.environ.get("EGOVIP_BANDAI")
    if env:
        p = Path(env)
        return p if p.is_dir() else None
    checkout = Path(__file__).resolve().parents[2]
    p = checkout.parent / "shared" / "data" / "bandai_bvh"
    return p if p.is_dir() else None


def weights_digest(path: str | Path) -> str:
    """``<stem>@<sha1[:12]>`` of a weights file and of its model card beside it
    (``MODEL.json``, if any): names exactly which weights made a cached artifact, so a
    network retrained under the same file name, or a card whose correction was refitted, is
    told apart from the old one."""
    import hashlib

    from egovip.errors import InputError

    path = Path(path)
    if not path.is_file():
        raise InputError(path, "weights file not found")
    card = path.with_suffix(".json")
    h = hashlib.sha1(path.read_bytes())
    if card.is_file():
        h.update(card.read_bytes())
    return f"{path.stem}@{h.hexdigest()[:12]}"
