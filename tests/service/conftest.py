from service_testing import SUMMARY, local_ray, stored_hopper  # noqa: F401  (fixtures)


def pytest_terminal_summary(terminalreporter):
    for line in SUMMARY:
        terminalreporter.write_line(line)
