from service_testing import stored_hopper  # noqa: F401  (fixtures)
