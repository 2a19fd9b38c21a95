"""Review tools over recorded traces (`hil trace info|plot|export|replay|compare`).

Pure functions over `hil.recording.read_trace`'s output: they depend on the trace format
(`hil.recording.schemas`) and public APIs only, never on runtime internals.
"""
