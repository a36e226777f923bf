"""/api/record: start and stop an MCAP recording, and see it (and any replay) progress."""

from __future__ import annotations

import re
from typing import Any

from fastapi import APIRouter, Depends, HTTPException, Query

from robotd.api.auth import require_token

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")


def _recorder(ctx: Any) -> Any:
    rec = ctx.recorder
    if rec is None:
        raise HTTPException(503, detail="recording is not part of this build (robotd.record is missing)")
    return rec


def router(ctx: Any) -> APIRouter:
    r = APIRouter(prefix="/api/record", tags=["record"])

    @r.get("")
    async def status() -> dict[str, Any]:
        """Whether a recording runs (file, duration, messages per channel) and, with --replay, the replay's progress."""
        out: dict[str, Any] = ctx.recorder.status() if ctx.recorder is not None else {"recording": False}
        out["replay"] = ctx.replay.status() if ctx.replay is not None else None
        return out

    @r.post("/start", dependencies=[Depends(require_token)])
    async def start(
        file: str | None = Query(
            None,
            description="file name (letters, digits, . _ -) ending in .mcap, written under <data_dir>/recordings/; "
            "default robotd-<date>-<time>.mcap",
        ),
    ) -> dict[str, Any]:
        """Start recording every channel to MCAP (Foxglove opens it). 409 if a recording already runs."""
        rec = _recorder(ctx)
        if rec.recording:
            raise HTTPException(409, detail=f"already recording to {rec.status()['file']}; POST /api/record/stop first")
        path = None
        if file is not None:
            # Only a bare name: the API must not let a client write anywhere the daemon can.
            if not _NAME.match(file) or not file.lower().endswith(".mcap"):
                raise HTTPException(
                    422, detail=f"file {file!r} must be a plain file name ending in .mcap (no folders); it is written under data_dir/recordings/"
                )
            path = ctx.cfg.data_path() / "recordings" / file
            if path.exists():
                raise HTTPException(409, detail=f"{path} exists already; choose another name")
        try:
            return await rec.start(path)
        except OSError as e:
            raise HTTPException(500, detail=f"cannot create the recording: {e.strerror or e} (check data_dir permissions and free space)") from None

    @r.post("/stop", dependencies=[Depends(require_token)])
    async def stop() -> dict[str, Any]:
        """Finish the recording (writes the index so Foxglove opens it instantly) and report what it holds."""
        rec = _recorder(ctx)
        if not rec.recording:
            raise HTTPException(409, detail="no recording is running; POST /api/record/start begins one")
        return await rec.stop()

    return r
