"""Built-in plants, one per module.

Each module documents its physics, units, every number and its source, and what
is a surrogate. Plants register through the ``cbf_tune.plants`` entry-point
group (see ``pyproject.toml``); list them with ``cbf-tune plants``.
"""
