"""``GET /v1/jobs/{id}/model``: a job's identified model(s), as JSON or as a MATLAB file.

The worker stores the model document (``service.kinds.base.model_document``) as the artifact
``model.json`` of every kind that names its model; this router serves it, or converts it with
``scipy.io.savemat`` (``?format=mat``) into variables from which MATLAB builds ``idpoly(A, B, [], [], [],
0, Ts)`` / ``tf``: ``A`` (row), ``B`` (one row per input, the delay's leading zeros included, as ``idpoly``
expects), ``Ts``, ``nk``, ``u_offset``, ``y_offset``, the state-space ``ss_A`` .. ``ss_D``, and ``models``
(a cell array of one such struct per output) with ``output_names`` / ``input_names``.
"""

from __future__ import annotations

import io
import json
from typing import Any, Literal

import numpy as np
from fastapi import APIRouter, Query, Response

from service.dependencies import StorageDep
from service.problems import TYPE_BASE, ProblemError
from service.routes.body import JSONBodyRoute
from service.routes.jobs import FinishedJob
from service.storage import NotFound

router = APIRouter(prefix="/v1/jobs", tags=["jobs"], route_class=JSONBodyRoute)

MODEL_ARTIFACT = "model.json"


def _mat_struct(entry: dict[str, Any]) -> dict[str, Any]:
    """One output's model as MATLAB variables (floats; ``nan`` where JSON had null)."""

    def arr(x: Any) -> np.ndarray:
        return np.atleast_1d(np.asarray(x if x is not None else np.nan, dtype=float))

    if entry.get("type") != "arx":
        return {"type": entry.get("type", ""), "num": arr(entry["num"]), "den": arr(entry["den"]),
                "Ts": float(entry["dt"]) if entry.get("dt") is not None else 0.0}
    b = np.atleast_2d(arr(entry["b"]))
    nk = np.atleast_1d(np.asarray(entry["delay"], dtype=float))
    nk = np.broadcast_to(nk, (b.shape[0],))
    width = int(b.shape[1] + nk.max())
    B = np.zeros((b.shape[0], width))
    for i in range(b.shape[0]):
        B[i, int(nk[i]) : int(nk[i]) + b.shape[1]] = b[i]
    ss = entry["state_space"]
    return {
        "type": "arx",
        "A": np.atleast_2d(arr(entry["a"])),
        "B": B,
        "Ts": float(entry["dt"]),
        "nk": nk.astype(float),
        "u_offset": arr(entry.get("u_offset", 0.0)),
        "y_offset": float(entry.get("y_offset") or 0.0),
        "ss_A": np.atleast_2d(np.asarray(ss["A"], dtype=float)),
        "ss_B": np.atleast_2d(np.asarray(ss["B"], dtype=float)),
        "ss_C": np.atleast_2d(np.asarray(ss["C"], dtype=float)),
        "ss_D": np.atleast_2d(np.asarray(ss["D"], dtype=float)),
    }


def mat_bytes(document: dict[str, Any]) -> bytes:
    """The model document as a MATLAB 5 ``.mat`` file (``scipy.io.savemat``)."""
    import scipy.io

    structs = [_mat_struct(e) for e in document["models"]]
    variables: dict[str, Any] = dict(structs[0])
    cell = np.empty((len(structs),), dtype=object)
    for i, st in enumerate(structs):
        cell[i] = st
    variables["models"] = cell
    variables["output_names"] = np.array([e["output"] for e in document["models"]], dtype=object)
    variables["input_names"] = np.array(document["models"][0].get("inputs", []), dtype=object)
    buf = io.BytesIO()
    scipy.io.savemat(buf, variables, do_compression=True, oned_as="row")
    return buf.getvalue()


@router.get(
    "/{job_id}/model",
    summary="The job's identified model(s): JSON, or a MATLAB file (?format=mat)",
    responses={
        200: {"content": {"application/json": {}, "application/x-matlab-data": {
            "schema": {"type": "string", "format": "binary"}}}},
        404: {},
        409: {},
    },
)
def get_model(
    storage: StorageDep,
    doc: FinishedJob,
    format: Literal["json", "mat"] = Query("json", description="json: the model document; mat: MATLAB file."),
) -> Response:
    """Polynomials, delay, sample time, operating point and state-space form of each output's model."""
    job_id = doc["id"]
    try:
        data = storage.artifact_bytes(job_id, MODEL_ARTIFACT)
    except NotFound:
        raise ProblemError(
            404,
            "No model",
            f"job {job_id} ({doc['kind']}) has no model document: its kind does not produce a model that "
            "leaves the service",
            type_=TYPE_BASE + "model-not-found",
        ) from None
    if format == "json":
        return Response(data, media_type="application/json")
    return Response(
        mat_bytes(json.loads(data)),
        media_type="application/x-matlab-data",
        headers={"Content-Disposition": f'attachment; filename="{job_id}_model.mat"'},
    )
