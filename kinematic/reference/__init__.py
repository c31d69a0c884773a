"""Cross-check references for the kinematic layer: a second collision engine (PyBullet) and a second repair solver
(casadi + IPOPT). Tests and benches compare the fast path against them; no runtime path imports them."""
