"""The flights: the whole formation in one process (:mod:`.local`, the reference) and the
distributed one, a process per role (:mod:`.agent_process`, :mod:`.leader_process`, and the
supervisor: :mod:`.supervisor` run by :mod:`.supervisor_process`), started together by
:mod:`.launcher`."""
