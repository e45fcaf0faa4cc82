"""Policy bundles shipped with the package (``policies/bundles/NAME/``), named in a site file as
``[site] initial_policy = "shipped:NAME"``.

Each directory is a bundle as :func:`policies.rl.bundle.load_bundle` reads it (a manifest listing
the SHA-256 of every file), built by the command in its ``SHIPPED.md``. This module needs no torch:
the site file is checked at load without loading a network.
"""

from __future__ import annotations

from pathlib import Path

SHIPPED_DIR = Path(__file__).resolve().parent
SHIPPED_PREFIX = "shipped:"


class BundleRefError(ValueError):
    """A bundle reference that names no bundle."""


def resolve_bundle_ref(ref: str, relative_to: Path | None = None) -> Path:
    """The directory a site file's bundle reference names: ``shipped:NAME`` (a bundle of this
    package) or a path (relative to ``relative_to``, the site file's directory). Raises
    :class:`BundleRefError` when it holds no bundle manifest."""
    if ref.startswith(SHIPPED_PREFIX):
        name = ref[len(SHIPPED_PREFIX):]
        if not name or "/" in name or name.startswith("."):
            raise BundleRefError(f"{ref!r}: a shipped bundle is named by one directory name")
        path = SHIPPED_DIR / name
        if not (path / "manifest.json").is_file():
            have = sorted(p.name for p in SHIPPED_DIR.iterdir() if (p / "manifest.json").is_file())
            raise BundleRefError(f"{ref!r}: no shipped bundle of that name (shipped: {', '.join(have) or 'none'})")
        return path
    path = Path(ref)
    if not path.is_absolute() and relative_to is not None:
        path = relative_to / path
    if not (path / "manifest.json").is_file():
        raise BundleRefError(f"{ref!r}: {path} is not a policy bundle (no manifest.json)")
    return path.resolve()
