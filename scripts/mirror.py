#!/usr/bin/env python3
"""Mirror a source tree into a build directory at a fixed path, touching only what changed.

    python3 scripts/mirror.py SOURCE DEST

Cargo identifies the workspace's own crates by their path, and judges their freshness by file
modification times: a clone at a new path recompiles every workspace crate, and a fresh clone
at the same path has every file newer than the last build. `.ci/run` therefore builds from a
mirror at a fixed path beside its target directory. This script makes DEST hold exactly the
files of SOURCE (without `.git` and a top-level `target`): a file whose bytes and executable bit
already match is left alone (its old modification time keeps Cargo's and rustc's incremental
caches valid), a file that differs is rewritten (atomically: a temporary file renamed over it),
and anything in DEST that SOURCE does not have is deleted (also files the last run's build or
tests wrote there). Prints one line: how many files were kept, written and deleted.
"""

from __future__ import annotations

import os
import shutil
import stat
import sys
import tempfile
from pathlib import Path

SKIP_TOP = {".git", "target"}


def source_entries(src: Path) -> dict[Path, os.stat_result]:
    """Every file and symlink under `src` (relative path -> lstat), without SKIP_TOP at the top."""
    entries: dict[Path, os.stat_result] = {}
    for root, dirs, files in os.walk(src):
        rel_root = Path(root).relative_to(src)
        if rel_root == Path("."):
            dirs[:] = [d for d in dirs if d not in SKIP_TOP]
        for name in dirs + files:
            path = Path(root) / name
            st = path.lstat()
            if stat.S_ISDIR(st.st_mode):
                continue
            entries[rel_root / name] = st
        # Symlinked directories are listed in `dirs` but os.walk does not descend into them.
        for d in list(dirs):
            if (Path(root) / d).is_symlink():
                entries[rel_root / d] = (Path(root) / d).lstat()
                dirs.remove(d)
    return entries


def same_file(a: Path, a_st: os.stat_result, b: Path) -> bool:
    try:
        b_st = b.lstat()
    except FileNotFoundError:
        return False
    if stat.S_ISLNK(a_st.st_mode) or stat.S_ISLNK(b_st.st_mode):
        return stat.S_ISLNK(a_st.st_mode) and stat.S_ISLNK(b_st.st_mode) and os.readlink(a) == os.readlink(b)
    if not stat.S_ISREG(b_st.st_mode) or a_st.st_size != b_st.st_size:
        return False
    if (a_st.st_mode & 0o111) != (b_st.st_mode & 0o111):
        return False
    with open(a, "rb") as fa, open(b, "rb") as fb:
        while True:
            x, y = fa.read(1 << 20), fb.read(1 << 20)
            if x != y:
                return False
            if not x:
                return True


def remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    else:
        path.unlink()


def write(src: Path, src_st: os.stat_result, dest: Path) -> None:
    dest.parent.mkdir(parents=True, exist_ok=True)
    if dest.is_dir() and not dest.is_symlink():
        shutil.rmtree(dest)
    if stat.S_ISLNK(src_st.st_mode):
        if dest.exists() or dest.is_symlink():
            dest.unlink()
        os.symlink(os.readlink(src), dest)
        return
    fd, tmp = tempfile.mkstemp(dir=dest.parent, prefix=".mirror-")
    try:
        with os.fdopen(fd, "wb") as out, open(src, "rb") as inp:
            shutil.copyfileobj(inp, out, 1 << 20)
        os.chmod(tmp, stat.S_IMODE(src_st.st_mode))
        os.replace(tmp, dest)
    except BaseException:
        os.unlink(tmp)
        raise


def mirror(src: Path, dest: Path) -> tuple[int, int, int]:
    src, dest = src.resolve(), dest.resolve()
    if dest == src or src in dest.parents or dest in src.parents:
        raise SystemExit(f"mirror: {dest} and {src} must not contain each other")
    dest.mkdir(parents=True, exist_ok=True)
    wanted = source_entries(src)
    kept = written = deleted = 0
    for rel, st in sorted(wanted.items()):
        # A file in the way of a directory (or the reverse) goes first.
        for parent in reversed(rel.parents[:-1]):
            p = dest / parent
            if p.is_symlink() or (p.exists() and not p.is_dir()):
                p.unlink()
                deleted += 1
        if same_file(src / rel, st, dest / rel):
            kept += 1
        else:
            write(src / rel, st, dest / rel)
            written += 1
    wanted_dirs = {p for rel in wanted for p in rel.parents}
    for root, dirs, files in os.walk(dest, topdown=True):
        rel_root = Path(root).relative_to(dest)
        for name in files:
            rel = rel_root / name
            if rel not in wanted:
                (dest / rel).unlink()
                deleted += 1
        for d in list(dirs):
            rel = rel_root / d
            if rel in wanted:  # a symlink to a directory, already handled
                dirs.remove(d)
            elif rel not in wanted_dirs:
                remove(dest / rel)
                deleted += 1
                dirs.remove(d)
    return kept, written, deleted


def main(argv: list[str]) -> int:
    if len(argv) != 3 or argv[1] in ("-h", "--help"):
        print(__doc__.strip(), file=sys.stderr)
        return 2
    kept, written, deleted = mirror(Path(argv[1]), Path(argv[2]))
    print(f"mirror {argv[1]} -> {argv[2]}: {kept} files unchanged, {written} written, {deleted} deleted")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
