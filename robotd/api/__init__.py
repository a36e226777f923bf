"""The HTTP/WebSocket face of the daemon: REST, telemetry, MJPEG video, the dashboard."""
