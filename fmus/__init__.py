"""FMI 2.0 co-simulation FMUs (pythonfmu) that adapt :mod:`mechanics` and
:mod:`biology`; no physics here."""
