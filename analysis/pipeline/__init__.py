"""The experiment pipeline: the thesis's chapter 5 (``benchmarks/reproduce_thesis.py``) and the
held-out "how human is it" table (``benchmarks/human_likeness.py``) as resumable runs of
stages, each stage the project's own command run as a child process.

Modules, in the order they import each other (none imports one below it, or ``benchmarks``):

- ``presets``: the thesis's numbers, each ``--scale``'s budgets, the deviation table;
- ``results``: reading what the stages wrote (``table.csv``, ``metrics.csv``);
- ``stages``: :class:`~analysis.pipeline.stages.Pipeline` (``stages.json``, skip, resume,
  ``--print-plan``, the two lanes of ``--jobs 2``) and the shared stages;
- ``findings``: the thesis's findings as judged comparisons, one function each;
- ``likeness_table``: the held-out table and the goal imitator criteria;
- ``human_likeness``: the held-out pipeline's presets, its trained rows (``ROWS``) and stages;
- ``report``: ``report.md``;
- ``thesis``: the thesis pipeline's stages in order.
"""
