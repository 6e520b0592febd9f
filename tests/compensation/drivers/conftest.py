"""The drivers' tests share the service tests' plans of the test disc."""

from tests.compensation.service.conftest import plans  # noqa: F401 (the fixture)
