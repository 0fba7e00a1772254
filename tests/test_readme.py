"""The README's code runs as written, and its links resolve.

Every fenced ``python`` block of README.md runs in order in ONE shared namespace, like the cells
of a notebook (a later block uses the dataset and the imports of the first). A block whose first
line is a file-name comment such as ``# mypkg/policy.py`` is a module of the reader's own
package: all such blocks are written to their paths first (so the package is complete when it is
first imported), and the other blocks import them. All of it runs in a temporary working
directory (on ``sys.path``, for ``mypkg``) with a temporary ``MINARI_DATASETS_PATH`` and
``MUJOCO_GL=egl``.
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

import gymnasium as gym
import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"

_FENCE = re.compile(r"^```python\n(.*?)^```", re.DOTALL | re.MULTILINE)
_FILE_HEADER = re.compile(r"#\s*(\w+(?:/\w+)*\.py)\s*$")
# [text](target) and ![alt](target); the target ends at whitespace or ")".
_LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)[^)]*\)")


def python_blocks(text: str) -> list[str]:
    return [m.group(1) for m in _FENCE.finditer(text)]


def relative_links(path: Path) -> list[str]:
    """Link targets of a markdown file that point into the repository (no URL, no anchor)."""
    text = re.sub(r"^```.*?^```", "", path.read_text(), flags=re.DOTALL | re.MULTILINE)
    targets = [m.group(1) for m in _LINK.finditer(text)]
    return [t for t in targets if not re.match(r"[a-z][a-z0-9+.-]*:|#", t)]


@pytest.mark.slow
def test_readme_python_blocks_run(tmp_path, monkeypatch):
    blocks = python_blocks(README.read_text())
    assert blocks, "README.md has no ```python block"
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    monkeypatch.setenv("MUJOCO_GL", "egl")
    monkeypatch.syspath_prepend(str(tmp_path))
    modules_before = set(sys.modules)
    envs_before = set(gym.registry)
    namespace: dict = {"__name__": "__readme__"}
    code = []
    for i, block in enumerate(blocks, 1):
        header = _FILE_HEADER.fullmatch(block.splitlines()[0])
        if header:
            target = tmp_path / header.group(1)
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_text(block)
        else:
            code.append(compile(block, f"README.md python block {i}", "exec"))
    assert code, "README.md has no runnable ```python block"
    try:
        for compiled in code:
            exec(compiled, namespace)
    finally:
        # The reader's package and its env ids must not leak into other tests.
        for name in set(sys.modules) - modules_before:
            if name.split(".")[0] not in {"vfp_envs", "demos", "policies", "evaluation"}:
                module = sys.modules[name]
                if str(getattr(module, "__file__", "") or "").startswith(str(tmp_path)):
                    del sys.modules[name]
        for env_id in set(gym.registry) - envs_before:
            del gym.registry[env_id]


def test_readme_shows_the_two_commands():
    text = README.read_text()
    assert "make quickstart" in text and "make test" in text


def test_readme_is_short():
    assert len(README.read_text().splitlines()) <= 300


@pytest.mark.parametrize(
    "page", [README, *sorted((ROOT / "docs").rglob("*.md"))], ids=lambda p: str(p.relative_to(ROOT))
)
def test_relative_links_resolve(page):
    missing = [
        target
        for target in relative_links(page)
        if not (page.parent / target.split("#")[0]).exists()
    ]
    assert not missing, f"{page.relative_to(ROOT)} links to missing files: {missing}"
