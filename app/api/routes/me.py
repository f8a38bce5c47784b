"""The signed-in supervisor's own work: ``GET /api/v1/me/answers``, their recent answers
and corrections, each with whether it still holds (undone or changed since)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query

from ..deps import ObjectsDB, StreamFilter, Supervisor
from ..public import my_answer
from ..schemas import MyAnswersPublic

__all__ = ["router"]

router = APIRouter(prefix="/api/v1/me", tags=["auth"])


@router.get("/answers")
def my_answers(
    objects: ObjectsDB,
    who: Supervisor,
    stream: StreamFilter = None,
    limit: Annotated[int, Query(ge=1, le=200)] = 20,
) -> MyAnswersPublic:
    """The signed-in supervisor's answers and corrections, newest first, from the stored
    answers: what survives a reload, with what to undo or correct."""
    data = [my_answer(r) for r in objects.answers_by_user(who.id, limit, stream)]
    return MyAnswersPublic(data=data, count=len(data))
