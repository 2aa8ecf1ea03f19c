"""Plausibility verdicts, qualifiers and fallback modes: pure, no I/O, no clock.

:class:`~vtms_ecu.supervision.supervisor.Supervisor` is called by the service core once per
input frame and once per tick and answers with a verdict (faults, mode, qualifiers and the
model inputs with their substitutes).
"""
