"""The extractor of another git revision (default ``main``), importable next to this checkout's.

Loads ``usrobot/vision/*.py`` of that revision into a private package with its imports redirected to it,
so benchmarks and figures can run the old and the new extractor side by side in one process.

    from reference_vision import load
    old = load("main")            # module with PointExtractor, extract_points, VisionParams
"""

from __future__ import annotations

import importlib.util
import subprocess
import sys
import types
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def load(ref: str = "main", name: str | None = None) -> types.ModuleType:
    """The ``extract`` module of ``usrobot.vision`` at git revision ``ref`` (its package in ``sys.modules``)."""
    pkg = name or f"_vision_{ref.replace('/', '_').replace('-', '_')}"
    if f"{pkg}.extract" in sys.modules:
        return sys.modules[f"{pkg}.extract"]
    listing = subprocess.run(
        ["git", "-C", str(REPO), "ls-tree", "--name-only", f"{ref}:usrobot/vision"],
        check=True, capture_output=True, text=True,
    ).stdout.split()
    package = types.ModuleType(pkg)
    package.__path__ = []
    sys.modules[pkg] = package
    sources = {}
    for file in listing:
        if file.endswith(".py") and file != "__init__.py":
            text = subprocess.run(
                ["git", "-C", str(REPO), "show", f"{ref}:usrobot/vision/{file}"],
                check=True, capture_output=True, text=True,
            ).stdout
            text = text.replace("usrobot.vision.", f"{pkg}.")
            text = text.replace("from usrobot.vision import", f"from {pkg} import")
            sources[file[:-3]] = text
    pending = dict(sources)
    while pending:  # modules in import order: retry the ones whose imports are not loaded yet
        progress = False
        for mod, text in list(pending.items()):
            spec = importlib.util.spec_from_loader(f"{pkg}.{mod}", loader=None)
            module = importlib.util.module_from_spec(spec)
            sys.modules[f"{pkg}.{mod}"] = module
            try:
                exec(compile(text, f"{ref}:usrobot/vision/{mod}.py", "exec"), module.__dict__)
            except ImportError:
                del sys.modules[f"{pkg}.{mod}"]
                continue
            setattr(package, mod, module)
            del pending[mod]
            progress = True
        if not progress:
            raise ImportError(f"cannot load usrobot/vision of {ref}: {sorted(pending)}")
    return sys.modules[f"{pkg}.extract"]
