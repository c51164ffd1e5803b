"""A commit of this repository checked out beside it, for benchmarks that time it against this checkout."""
from __future__ import annotations

import contextlib
import os
import subprocess
import tempfile


def short_rev(repo: str, commit: str) -> str:
    """`commit` (any ref) as its short hash, so that labels and JSON files name the commit, not a moving ref;
    ValueError with git's message if it names none."""
    rev = subprocess.run(["git", "-C", repo, "rev-parse", "--short", commit], capture_output=True, text=True)
    if rev.returncode != 0:
        raise ValueError(f"--commit {commit}: {rev.stderr.strip()}")
    return rev.stdout.strip()


@contextlib.contextmanager
def checkout(repo: str, commit: str):
    """A temporary detached `git worktree` of `commit` -> its path; removed and pruned on exit. Its kernels
    build there on first use (their build is keyed by the source folder: `vidar_world.model.fused`)."""
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "old")
        subprocess.run(["git", "-C", repo, "worktree", "add", "--detach", path, commit], check=True, capture_output=True)
        try:
            yield path
        finally:
            subprocess.run(["git", "-C", repo, "worktree", "remove", "--force", path], capture_output=True)
            subprocess.run(["git", "-C", repo, "worktree", "prune"], capture_output=True)
