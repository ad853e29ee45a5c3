//! `/openapi.json`: the API description, written by hand beside the routes in `mod.rs`.

use serde_json::{json, Value};

fn op(summary: &str, ok: &str) -> Value {
    json!({
        "summary": summary,
        "responses": {
            "200": {"description": ok, "content": {"application/json": {}}},
            "401": {"description": "Missing or wrong bearer token (only when a token is configured)."}
        }
    })
}

/// The OpenAPI 3.1 document. Failed pipeline requests answer the status of their error's
/// reaction (`parallax_capture::Reaction`: 400 fix the request, 409 conflict with the state,
/// 503 device gone or busy, 507 storage full, 500 host failure). Every operation can answer 403 (the browser guard in `mod.rs`:
/// a Host or Origin that is not this daemon's), and every POST 415 (no JSON content type).
pub fn spec() -> Value {
    let mut doc = paths();
    if let Some(paths) = doc.get_mut("paths").and_then(Value::as_object_mut) {
        for (method, operation) in paths
            .values_mut()
            .filter_map(Value::as_object_mut)
            .flat_map(|ops| ops.iter_mut())
        {
            let Some(responses) = operation
                .get_mut("responses")
                .and_then(Value::as_object_mut)
            else {
                continue;
            };
            responses.insert(
                "403".into(),
                json!({"description": "Cross-site request refused: Host is not the bound address or an --allow-host name, Origin is foreign or null, Sec-Fetch-Site is cross-site, or a cross-site websocket upgrade."}),
            );
            if method == "post" {
                responses.insert(
                    "415".into(),
                    json!({"description": "A POST without `Content-Type: application/json` (so no form or text/plain request from a page reaches a handler)."}),
                );
            }
        }
    }
    doc
}

fn paths() -> Value {
    json!({
        "openapi": "3.1.0",
        "info": {
            "title": "Parallax capture daemon",
            "version": env!("CARGO_PKG_VERSION"),
            "description": "Control and monitoring of a multi-camera rig. Binds 127.0.0.1 by default; with a token configured every request needs `Authorization: Bearer <token>`."
        },
        "components": {"securitySchemes": {"bearer": {"type": "http", "scheme": "bearer"}}},
        "security": [{"bearer": []}],
        "paths": {
            "/healthz": {"get": op("Liveness: the process serves requests.", "`ok`")},
            "/readyz": {"get": {
                "summary": "Readiness: every rig camera is connected.",
                "responses": {"200": {"description": "ready"}, "503": {"description": "`missing` lists absent cameras"}}
            }},
            "/cameras": {"get": op("Rig cameras with connection state, counters and clock estimates.", "array of cameras")},
            "/status": {"get": op("Pipeline status: cameras, drops by reason, frameset counts, skew and latency percentiles, queue depths, free disk, recording, calibration coverage.", "status object")},
            "/sessions": {"get": op("Sessions under the storage root, newest first.", "array of sessions")},
            "/record/start": {"post": {
                "summary": "Start recording a session.",
                "requestBody": {"required": false, "content": {"application/json": {"schema": {
                    "type": "object",
                    "properties": {
                        "id": {"type": "string", "pattern": "^[A-Za-z0-9_.-]+$"},
                        "kind": {"enum": ["scene", "calibration"]},
                        "calibration_id": {"type": "string"},
                        "encoding": {"enum": ["png", "raw"]},
                        "direct_io": {"type": "boolean", "default": true, "description": "write frame files with O_DIRECT (page cache bypassed); false: buffered. Buffered anyway where the file system refuses O_DIRECT"}
                    }
                }}}},
                "responses": {
                    "201": {"description": "recording status"},
                    "400": {"description": "bad request: the session id is not a plain name (letters, digits, - _ .)"},
                    "409": {"description": "conflict: already recording, or a session of that id exists"},
                    "507": {"description": "insufficient storage: the disk is full or below the rig's [storage] min_free_mb"},
                    "500": {"description": "the host failed (I/O error, writer thread could not start)"}
                }
            }},
            "/record/stop": {"post": {
                "summary": "Stop the recording; returns how it ended.",
                "responses": {
                    "200": {"description": "recording summary (also when the recording had already stopped by itself: disk full, I/O error)"},
                    "409": {"description": "conflict: not recording"},
                    "507": {"description": "insufficient storage: closing the session ran out of disk"},
                    "500": {"description": "closing the session failed (I/O error, writer thread panicked)"}
                }
            }},
            "/trigger": {"post": {
                "summary": "Fire the rig trigger `count` times (default 1).",
                "requestBody": {"required": false, "content": {"application/json": {"schema": {
                    "type": "object", "properties": {"count": {"type": "integer", "minimum": 1, "maximum": 1800}}
                }}}},
                "responses": {
                    "200": {"description": "queued"},
                    "400": {"description": "count outside 1..=1800"},
                    "409": {"description": "conflict: the rig is free-running (no trigger)"},
                    "503": {"description": "unavailable: the trigger queue is full (retry), or the trigger device is gone (arming failed; see /events)"}
                }
            }},
            "/preview/{camera}.jpg": {"get": {
                "summary": "Low-rate JPEG thumbnail of a camera (MJPEG frames as received). `.png` also works for GREY8/RGB8 cameras.",
                "parameters": [{"name": "camera", "in": "path", "required": true, "schema": {"type": "string"}}],
                "responses": {"200": {"description": "image/jpeg"}, "404": {"description": "unknown camera"}, "503": {"description": "no frame yet"}}
            }},
            "/events": {"get": {
                "summary": "WebSocket: `hello` first, then one JSON text message per event (drops, unplug, replug, errors, disk full), and `{\"event\": \"lagged\", \"missed\": n}` where this socket fell behind and lost n events.",
                "responses": {"101": {"description": "switching protocols"}}
            }},
            "/metrics": {"get": {
                "summary": "Prometheus text: frames_total, frames_dropped_total{reason}, framesets_total, frameset skew histogram, queue depth, free disk, cameras connected, clock offset and drift.",
                "responses": {"200": {"description": "text/plain; version=0.0.4"}}
            }},
            "/openapi.json": {"get": op("This document.", "OpenAPI 3.1")}
        }
    })
}
