"""The robustness suite: many flights in parallel, judged and tabulated (``ndmpc suite``,
``ndmpc sweep``)."""
