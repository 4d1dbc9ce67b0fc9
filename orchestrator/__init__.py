"""The master algorithm and everything around it.

Staggered coupling of mechanics and biology, the monolithic reference,
scenarios, results, figures and the command line.
"""
