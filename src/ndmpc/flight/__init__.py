"""The flights: the whole formation in one process (:mod:`.local`, the reference) and the
distributed one, a process per role (:mod:`.agent`, :mod:`.leader`, :mod:`.supervisor`,
started together by :mod:`.launcher`)."""
