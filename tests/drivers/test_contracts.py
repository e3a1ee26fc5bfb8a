"""The driver-core import contract names every module of the core (a new one is not missed).

import-linter cannot say "drivers but not drivers.bullet", so pyproject lists the core's
modules one by one; this keeps that list equal to the files in drivers/.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[2]


def _contract(contract_id: str) -> dict[str, Any]:
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]
    return next(c for c in config["contracts"] if c["id"] == contract_id)


def test_the_core_contracts_name_every_core_module() -> None:
    core = {f"drivers.{p.stem}" for p in (ROOT / "drivers").glob("*.py") if p.stem != "__init__"}
    assert set(_contract("driver-core")["source_modules"]) == core
    layer = next(x for x in _contract("layers")["layers"] if "drivers.base" in x)
    assert {m.strip() for m in layer.split(":")} == core
