"""FMI 2.0 co-simulation FMUs (pythonfmu) that adapt mechanics and biology.

No physics here: the slaves copy inputs into arrays, call the numerics and expose outputs.
"""
