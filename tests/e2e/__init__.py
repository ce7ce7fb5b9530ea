"""The browser and sweep-client tests against one `condt serve` (see conftest.live_service)."""
