"""The report's sections, one module each, turning report data into :mod:`~cubelog.reports.spec`
blocks: :mod:`.answer` (the CoM per estimator and the recommendation), :mod:`.summary` (the
log: file, topics, damage, signal sources), :mod:`.flight` (IMU, attitude, position,
actuators), :mod:`.internals` (estimator internals), :mod:`.com` (the CoM estimates and their
figure), :mod:`.comparison` (the comparison and Monte-Carlo tables), :mod:`.allocation` (the
allocation replay) and :mod:`.sweep` (parameter sweeps). :mod:`.formatting` and
:mod:`.timebase` hold what they share: number formats and words, and the log's time base.

:func:`cubelog.reports.content.build_document` puts them in order. Sections import
:mod:`cubelog.reports.data`, :mod:`~cubelog.reports.spec` and each other (downwards) only,
never a renderer.
"""
