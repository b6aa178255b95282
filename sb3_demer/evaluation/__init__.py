"""How far to trust a reconstruction: fidelity metrics and figures."""
