"""``manyhands table``: the paper's Table II grid, every stage of every cell, resumable.

A cell is a (task, hand) pair; it holds one training run per algorithm and seed.
The stages (each one a ``manyhands`` command, called in-process):

1. ``operator`` -- scripted-operator demos, once per task (``OUT/demos/<task>/``);
2. ``translate`` -- retargeting to every hand of the grid, replay check, Minari
   datasets (``OUT/translated/<task>/``);
3. ``train`` -- one run per cell, algorithm and seed (``OUT/runs/<task>/<hand>/<algo>_seed<s>/``);
4. ``eval`` -- ``eval.json`` in the run folder.

Modules:

* :mod:`~manyhands.table.config` -- :class:`GridConfig`, the single source of the grid's defaults;
* :mod:`~manyhands.table.paper` -- the paper's Table II numbers;
* :mod:`~manyhands.table.manifest` -- ``grid.json``: each stage's status, written atomically;
* :mod:`~manyhands.table.stages` -- one function per stage, and what makes a stage fail;
* :mod:`~manyhands.table.grid` -- the loop over stages: skip done, resume partial, retry failed;
* :mod:`~manyhands.table.outputs` -- ``table.md``, ``table.json`` and ``curves.png``.
"""
