"""Exceptions that name the file and the problem."""

from __future__ import annotations

import os


class PonymitsubaError(Exception):
    """Base class of every error the library raises on purpose."""


class InputError(PonymitsubaError, ValueError):
    """Bad user input: a file or an argument that cannot be used.

    The message always starts with the offending file (when there is one),
    so that a user sees at once which input to fix.
    """

    def __init__(self, problem: str, path: str | os.PathLike | None = None):
        self.path = None if path is None else os.fspath(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}" if self.path else problem)


class MeshError(InputError):
    """A mesh file or mesh array that cannot be used."""


class RigError(PonymitsubaError):
    """The skeleton heuristic cannot rig this mesh."""


class BackendError(PonymitsubaError, RuntimeError):
    """Mitsuba / drjit cannot run here (no libLLVM, no CUDA, bad variant)."""
