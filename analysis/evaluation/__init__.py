"""``poet eval``: an agent's scores on named test suites (``suites``) over N seeds (``evaluate``)."""
