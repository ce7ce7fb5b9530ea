"""Request and response shapes of the API (the OpenAPI at /docs is generated from these): what
clients send (`requests`, and the search block in `service.search.spec`), and what each router
answers (`sweeps`, `runs`, `results`, `bundles`; `common` for what they share)."""
