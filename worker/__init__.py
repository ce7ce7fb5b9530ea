"""The workers: the only code that knows Ray.

`worker.trial` runs one trial (one `RunConfig`) in a background thread and reports its state;
`worker.ray_backend` wraps it in a detached, named Ray actor and gives the controller four verbs:
submit, attach, poll and stop. Nothing here imports the service or the database. The records a
trial is described by (`TrialSpec`, `TrialState`, `TrialOutcome`) are `condt.records`'.
"""
