"""The experiment service: the only code that knows HTTP and the database.

`service.app` is the composition root (API routers + the dashboard's router); `service.queries`
is what the dashboard and the REST routes read; `service.scheduler` drives the runs on Ray through
`worker.ray_backend`.
"""

__version__ = "0.1.0"
