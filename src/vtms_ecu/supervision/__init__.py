"""Plausibility verdicts, qualifiers and fallback modes: pure, no I/O, no clock.

:class:`~vtms_ecu.supervision.supervisor.Supervisor` is called by the service core once per
input frame, once per tick (the model inputs with their substitutes, the measurement the
observer may use) and once after each model step (the faults, mode and qualifiers to publish,
and whether to re-initialise the state).

Modules: ``inputs`` (signals, fault groups, limits, thresholds), ``checks`` (rate, frozen,
debounce, hold), ``model_monitor`` (state, energy balance, rationality), ``verdicts`` (what the
supervisor answers, the mode filter), ``diagnostics`` (counts and durations per fault).
"""
