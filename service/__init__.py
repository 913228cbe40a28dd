"""dm4d service: the HTTP API, the event streams, the dashboard and the service commands.

Owns the FastAPI app (``service.app.create_app``), its settings, API-key auth, the
streaming upload and probe, the job/artifact/event routes (websocket, SSE, JSON pages
replayed from Redis Streams), Prometheus metrics, the dashboard page, and the commands
``dm4d serve`` (embedded Redis + API + worker + reaper), ``dm4d api`` and ``dm4d submit``.

Import direction: imports ``api_schema``, redis, rq, fastapi (and PyAV/OpenCV to probe
uploads); never ``pipeline``, ``worker`` or torch — stage jobs are enqueued by the dotted
name ``worker.tasks.run_stage``, so the API image stays small.
"""
