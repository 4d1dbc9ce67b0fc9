"""Nodal bone density evolution by mass balance (pure numerics).

d rho / dt = c [ (rho/rho*)^(n-m) psi_neo - psi* ], node by node; no files,
no printing, no FMI.
"""
