"""The applications built on the library: the benchmark harness
(:mod:`torchcbf.apps.benchmark`, ``torchcbf benchmark``) and the Monte-Carlo
safety study (:mod:`torchcbf.apps.evaluation`, ``torchcbf evaluate``).

The command line reaches them; no module of the library imports them.
"""
