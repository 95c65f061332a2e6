"""How a scorer call with ``num_workers > 1`` runs its shares: the choices (torch-free, for the CLI).

Example:
    >>> from explorevla_rl.scoring.parallel import PARALLEL
    >>> PARALLEL
    ('threads', 'processes')
"""

#: how ``num_workers > 1`` run: threads of this process, or worker processes (CPU; `workers.py`)
PARALLEL = ("threads", "processes")
