from service_testing import local_ray, stored_hopper  # noqa: F401  (fixtures)
