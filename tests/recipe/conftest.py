"""One `chi0 demo --quick` run per test session, shared by the tests that read a finished run."""

from __future__ import annotations

from pathlib import Path

import pytest

from chi0.recipe.config import RecipeConfig


@pytest.fixture(scope="session")
def quick_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    from chi0.recipe.demo import run_demo  # here: collecting tests/recipe should not load the whole recipe

    out = tmp_path_factory.mktemp("demo")
    payload = run_demo(out, RecipeConfig.quick())
    return out, payload
