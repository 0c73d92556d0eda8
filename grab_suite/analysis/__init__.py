"""Studies on the suite's own physics and episodes, with plots and reports.

``baseline``: the constant-force stability study (thesis Sec. 4.2);
``slip_characterization``: the sphere-on-wall slip study (Figs. 3.4-3.6, 3.11).
"""

__all__ = ["baseline", "slip_characterization"]
