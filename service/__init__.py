"""The experiment service: the only code that knows HTTP and the database.

`service.app` builds the API's app (`lab.app` mounts the dashboard beside it); `service.sweeps`
(sweeps and runs) and `service.results` (tables, figures, histories) are what the dashboard and
the REST routes read and do; `service.scheduler` drives the runs on Ray through `worker.ray_backend`.
"""

__version__ = "0.1.0"
