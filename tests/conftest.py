"""Suite-wide fixtures: headless rendering, and an isolated Minari datasets folder."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is imported anywhere

import pytest  # noqa: E402


@pytest.fixture(autouse=True, scope="session")
def minari_root(tmp_path_factory: pytest.TempPathFactory):
    """Every test writes datasets into a fresh folder, never into the user's ~/.minari."""
    root = tmp_path_factory.mktemp("minari_datasets")
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(root)
    yield root
    if old is None:
        os.environ.pop("MINARI_DATASETS_PATH", None)
    else:
        os.environ["MINARI_DATASETS_PATH"] = old


@pytest.fixture(scope="session")
def avoiding_dataset(minari_root) -> str:
    """A small Avoiding demo dataset shared by the tests that only read it."""
    import demos

    dataset_id = "test/avoiding/shared-v0"
    demos.generate_dataset("vfp/Avoiding-v0", 48, seed=3, dataset_id=dataset_id, progress=False)
    return dataset_id
