"""Shapes every router's responses share."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel

from service.models import RUN_STATUSES

RunStatus = Literal[RUN_STATUSES]  # type: ignore[valid-type]


class Problem(BaseModel):
    detail: str
