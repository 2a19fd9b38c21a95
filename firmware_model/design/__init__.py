"""Design procedures of the thesis as pure functions returning a `DesignTable`.

* `design_ch5` (ch5.py): digital robust control, sec. 5.3.4 / Theorem 5.2, the window of w;
* `design_ch6` (ch6.py): hierarchical robust control, Theorem 6.1, gamma and (6.44);
* `table.py`: the result table (entries with source / computed / printed values, checks, both
  readings of the state sets, the one-line verdict);
* `worst_case.py`: the seeded sampling of the worst-case constants.

Modules are imported lazily by name (`firmware_model.design.ch5`) so that one procedure's
dependencies never load another's.
"""

from .table import STATE_SETS, Check, DesignError, DesignTable, Entry, Readings, Verdict

__all__ = ["STATE_SETS", "Check", "DesignError", "DesignTable", "Entry", "Readings", "Verdict"]
