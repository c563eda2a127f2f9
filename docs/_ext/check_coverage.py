"""Check that the built reference documents every public name (run by ``bash .ci/docs``).

Reads the built site's inventory (``docs/_build/html/objects.inv``) and, for each package of
the reference, the names in its ``__all__`` (``constrained_servo.exceptions``: every class it
defines). Exits 1 listing the names with no entry. autodoc leaves out a constant that a
package re-exports from a submodule: such a name needs an ``.. autodata::`` line on its page
(``docs/api/*.rst``). The exceptions that ``constrained_servo`` re-exports count as
documented on the page of ``constrained_servo.exceptions``.
"""

from __future__ import annotations

import importlib
import sys
from pathlib import Path

from sphinx.util.inventory import InventoryFile

ROOT = Path(__file__).resolve().parents[2]
INVENTORY = ROOT / "docs" / "_build" / "html" / "objects.inv"
PACKAGES = {
    "constrained_servo": "constrained_servo.rst",
    "constrained_servo.qp": "qp.rst",
    "constrained_servo.vision": "vision.rst",
    "constrained_servo.pink": "pink.rst",
    "constrained_servo.runtime": "runtime.rst",
    "constrained_servo.world": "world.rst",
    "constrained_servo.exceptions": "exceptions.rst",
}


def public_names(module_name: str) -> list[str]:
    """The names a package publishes: its ``__all__``, else the classes it defines."""
    module = importlib.import_module(module_name)
    names = getattr(module, "__all__", None)
    if names is None:
        names = [
            n
            for n, v in vars(module).items()
            if isinstance(v, type) and v.__module__ == module_name and not n.startswith("_")
        ]
    return list(names)


def documented() -> set[str]:
    """Every object name in the built inventory."""
    with INVENTORY.open("rb") as f:
        inventory = InventoryFile.load(f, "", lambda base, uri: uri)
    data = getattr(inventory, "data", inventory)  # Sphinx >= 8.2 wraps the mapping
    return {name for entries in data.values() for name in entries}


def main() -> int:
    """Print the public names that the site does not document; 1 if there is any."""
    sys.path.insert(0, str(ROOT))
    if not INVENTORY.exists():
        print(f"check_coverage: {INVENTORY} not found: build the site first (bash .ci/docs)")
        return 1
    names = documented()
    missing = []
    for package, page in PACKAGES.items():
        for name in public_names(package):
            full = f"{package}.{name}"
            if full in names or f"constrained_servo.exceptions.{name}" in names:
                continue
            missing.append(f"{full} (docs/api/{page})")
    if missing:
        print("check_coverage: public names the reference does not document:")
        print("\n".join(f"  {m}" for m in missing))
        return 1
    print(f"check_coverage: every public name of {len(PACKAGES)} packages is documented")
    return 0


if __name__ == "__main__":
    sys.exit(main())
