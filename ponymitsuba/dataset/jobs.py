"""Long render jobs: one output folder per job, sharding, resume, progress.

A job folder holds `job.json` (the resolved configuration, without the
shard and worker settings, which do not change what is written). Re-running
the same job resumes it: an item is done when all its files exist, and every
file is written to a temporary name and renamed, so a killed run never
leaves a truncated file. A folder holding another job's files (or anything
but a job) is refused unless `overwrite`.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

from ponymitsuba.errors import InputError
from ponymitsuba.io.atomic import write_text_atomic

JOB_FILE = "job.json"


@dataclass(frozen=True)
class Shard:
    """Part `index` of `count`: items i with i % count == index."""

    index: int = 0
    count: int = 1

    @classmethod
    def parse(cls, text: str | None) -> Shard:
        if not text:
            return cls()
        try:
            index, count = (int(part) for part in text.split("/"))
        except ValueError:
            raise InputError(f"--shard must look like I/N (e.g. 0/4), got {text!r}") from None
        if count < 1 or not 0 <= index < count:
            raise InputError(f"--shard {text}: need 0 <= I < N")
        return cls(index, count)

    def items(self, total: int) -> list[int]:
        return [i for i in range(total) if i % self.count == self.index]


def prepare_job_dir(out: str | os.PathLike, kind: str, config: dict, owned: list[str], overwrite: bool) -> Path:
    """Create or reopen `out` for this job; returns the folder.

    owned: the top-level names this kind of job writes (removed by `overwrite`).
    """
    out = Path(out)
    record = {"kind": kind, "config": config}
    job_file = out / JOB_FILE
    if out.exists() and not out.is_dir():
        raise InputError("output path exists and is not a folder", out)
    if job_file.is_file():
        try:
            existing = json.loads(job_file.read_text())
        except (OSError, json.JSONDecodeError):
            existing = None
        if existing == record:
            remove_stale_temporaries(out)  # a killed run may have left half-written temporaries
            return out  # the same job: resume
        if not overwrite:
            raise InputError(f"folder holds another job's files ({job_file} differs from this job); pass --overwrite to replace them", out)
    elif out.is_dir() and any(out.iterdir()) and not overwrite:
        raise InputError("folder is not empty and holds no ponymitsuba job; pass --overwrite to write into it anyway", out)
    if overwrite and out.is_dir():
        for name in owned + [JOB_FILE]:
            path = out / name
            if path.is_dir():
                shutil.rmtree(path)
            elif path.exists():
                path.unlink()
    out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(job_file, json.dumps(record, indent=2, sort_keys=True))
    return out


def remove_stale_temporaries(out: Path) -> int:
    """Delete the temporary files (``.name.XXXX.tmp.ext``) a killed run left behind."""
    count = 0
    for path in out.rglob(".*.tmp*"):
        if path.is_file():
            path.unlink()
            count += 1
    return count


@contextlib.contextmanager
def single_threaded_torch():
    """Run torch on one thread inside the block.

    A multi-threaded matrix product may split its sums differently when the
    machine is busy, which changes the last bits of posed vertices and so the
    bytes of every EXR; datasets must not depend on the load of the machine.
    """
    import torch

    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def progress_bar(total: int, description: str, disable: bool = False, unit: str = "frame"):
    """A tqdm bar counting frames (or another `unit`), with their rate."""
    from tqdm import tqdm

    return tqdm(total=total, desc=description, unit=unit, disable=disable, dynamic_ncols=True)
