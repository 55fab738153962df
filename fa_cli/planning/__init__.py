"""From a spec to planned jobs: reading and checking specs, filters, and the rate and CPU-hour estimates."""
