"""The master algorithm: staggered coupling of mechanics and biology, the
monolithic reference, scenarios, results and the command line."""
