"""The top floor: what puts the layers together, and so may import all of them.

`lab.app` composes the web app (the service's API and the dashboard's pages), `lab.server` runs it
in uvicorn (`condt serve`), `lab.demo` is `condt demo`, `lab.sweep` is `condt sweep` (a client of
the REST API that reads the service's estimate model), and `lab.cli` is the `condt` command: the
core's commands (`condt.cli`) plus these. Nothing below imports this package: the arrows
point dashboard → service → worker → condt, and only here do they all meet.
"""
