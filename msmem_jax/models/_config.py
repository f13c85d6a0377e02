"""JSON round trips of the networks' frozen config dataclasses (a checkpoint's ``config.json``)."""

from __future__ import annotations

import dataclasses
from typing import Mapping

__all__ = ["jsonable", "known_fields"]


def jsonable(x):
  """Nested dicts / lists of JSON builtins (tuples → lists)."""
  if isinstance(x, dict):
    return {str(k): jsonable(v) for k, v in x.items()}
  if isinstance(x, (list, tuple)):
    return [jsonable(v) for v in x]
  return x


def known_fields(kind, data, where: str) -> dict:
  """``data`` as a dict of ``kind``'s dataclass fields (ValueError naming ``where`` for anything else)."""
  if not isinstance(data, Mapping):
    raise ValueError(f"{where} must be a mapping of its fields, got {type(data).__name__}")
  known = {f.name for f in dataclasses.fields(kind)}
  unknown = sorted(set(data) - known)
  if unknown:
    raise ValueError(f"{where}: unknown field(s) {unknown}; known: {sorted(known)}")
  return dict(data)
