"""The REST API and live feed (FastAPI): :func:`service.api.app.create_app`.

Modules: ``app`` (the application and its middleware), ``routes/`` (one module
per resource), ``schemas`` (response models), ``errors`` (the one error
shape), ``auth`` (API keys, loopback-only access, body limit), ``feed`` (the
live feed hub and :func:`service.api.feed.publish`), ``db`` (read-only
queries, the store version and the response cache), ``params`` (time
parameters), ``context`` (what routes share).
"""
