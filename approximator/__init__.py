"""Action approximators fitted on learned Q-tables: Nadaraya-Watson kernel smoothing
(eqs. 16-21) and the sigmoid MLP (eq. 22).  Reserved for the approximator issue."""
