"""imaginejax: VLN-Imagine (visual imaginations for vision-and-language navigation) in JAX (pure functions over plain-pytree params)."""
import importlib.abc as _abc
import importlib.util as _util
import os as _os
import sys as _sys

__version__ = "0.1.0"

# train/ and checkpoints_convert/ are top-level folders of the repository (its layout) that install as
# imaginejax.train / imaginejax.checkpoints_convert (pyproject.toml's package-dir). Imported from a source
# tree (a checkout on sys.path, e.g. a second worktree, rather than the installed copy), this package finds
# them beside itself, so a checkout never runs another checkout's train/.
_ROOT = _os.path.dirname(_os.path.dirname(_os.path.abspath(__file__)))
_MAPPED = {f"{__name__}.{folder}": _os.path.join(_ROOT, folder) for folder in ("train", "checkpoints_convert")}


class _SourceTreeFolders(_abc.MetaPathFinder):
    def find_spec(self, fullname, path=None, target=None):
        folder = _MAPPED.get(fullname)
        if folder is None:
            return None
        return _util.spec_from_file_location(fullname, _os.path.join(folder, "__init__.py"),
                                             submodule_search_locations=[folder])


if _os.path.isfile(_os.path.join(_ROOT, "pyproject.toml")) and all(
        _os.path.isfile(_os.path.join(f, "__init__.py")) for f in _MAPPED.values()):
    _sys.meta_path.insert(0, _SourceTreeFolders())
