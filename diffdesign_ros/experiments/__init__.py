"""Experiments over the methods: dataset campaigns, baselines, studies, records, reports.

``campaign`` (runs recorded to bags for the prior's data), ``baselines`` (Adam and CEM curves
on held-out goals), ``efficiency`` (the design-efficiency study), ``step_noise`` and
``hidden_state`` (studies of the ground truth), ``claims`` (no two processes run one run),
``records`` (resumable run records), ``reports`` (figures), ``in_process`` (energies computed
in this process for the run loop). The methods and the run loop are :mod:`diffdesign_ros.optim`.
"""
