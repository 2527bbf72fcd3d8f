"""A fleet's column mappings: its loggers' header names, applied to every later upload of the fleet."""

from __future__ import annotations

from fastapi import APIRouter, Response, status

from app.api.deps import CurrentPrincipal, ManagerPrincipal, RowId, SessionDep
from app.schemas.column_mapping import ColumnMappingList, ColumnMappingPut, ColumnMappingRead
from app.schemas.common import PROBLEM_RESPONSES
from app.services import column_mappings

router = APIRouter(prefix="/api/v1/column-mappings", tags=["column mappings"])


@router.get("", response_model=ColumnMappingList, responses=PROBLEM_RESPONSES, summary="List column mappings")
def list_mappings(session: SessionDep, principal: CurrentPrincipal) -> ColumnMappingList:
    """The fleet's own header names and the canonical columns they are read as."""
    rows, total = column_mappings.list_mappings(session, principal)
    return ColumnMappingList(items=[ColumnMappingRead.model_validate(r) for r in rows], total=total)


@router.put(
    "",
    response_model=ColumnMappingRead,
    responses={
        **PROBLEM_RESPONSES,
        201: {"model": ColumnMappingRead, "description": "A new mapping was saved."},
    },
    summary="Save a column mapping",
    status_code=status.HTTP_200_OK,
)
def put_mapping(
    body: ColumnMappingPut, response: Response, session: SessionDep, principal: ManagerPrincipal
) -> ColumnMappingRead:
    """Read the header `source_name` as `target` in every later upload of this fleet (201 when new, 200 when
    the source's target changed). Admins and managers only. A target that is not a canonical header with a
    known unit is refused (400 `invalid-target`)."""
    row, created = column_mappings.put_mapping(session, principal, body.source_name, body.target)
    if created:
        response.status_code = status.HTTP_201_CREATED
    return ColumnMappingRead.model_validate(row)


@router.delete(
    "/{mapping_id}",
    status_code=status.HTTP_204_NO_CONTENT,
    responses=PROBLEM_RESPONSES,
    summary="Delete a column mapping",
)
def delete_mapping(mapping_id: RowId, session: SessionDep, principal: ManagerPrincipal) -> Response:
    """Later uploads read that header by the normal rules again (already stored trips are unchanged)."""
    column_mappings.delete_mapping(session, principal, mapping_id)
    return Response(status_code=status.HTTP_204_NO_CONTENT)
