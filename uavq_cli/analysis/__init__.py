"""Beyond a single session: the paper's experiment over many seeds (:mod:`.reproduce`; its vectorised
greedy-optimality check and the room as flat arrays in :mod:`.optimality`), the PID's step response before
and after tuning (:mod:`.tune`), and the figures (:mod:`.plots`; a room with levels' own in
:mod:`.plots_levels`, what all of them share in :mod:`.canvas`).

Each module is core library (it never prints); matplotlib is imported only by the functions that draw.
"""
