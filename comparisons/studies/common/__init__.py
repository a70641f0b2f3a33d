"""Pieces that several studies use, under public names (a study never imports another study).

* :mod:`.prad` — the pRad episode runs and their per-episode numbers (``prad-episodes`` makes
  and saves them; ``prad-trajectory`` and ``filters`` reuse them).
* :mod:`.lebt` — the LEBT start rule, run configs, trajectories, the practical-safety
  numbers and the loss/error figure (``lebt-c``, ``lebt-w``, ``lebt-envelope``).
* :mod:`.sweeps` — a study's runs as the cells of one sweep (:func:`.sweeps.sweep_runs`,
  :func:`.sweeps.run_parts`), with records reused from other studies' folders.
* :mod:`.steering` — knob units of the steering plant, the manual optimum and the detuned
  starts (``steering``, ``gradients``).
"""
