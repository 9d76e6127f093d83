"""Strict pydantic base model: every level forbids unknown keys (kiss-icp silently accepts typos)."""
from __future__ import annotations

from pydantic import BaseModel, ConfigDict


class StrictModel(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True, frozen=False)
