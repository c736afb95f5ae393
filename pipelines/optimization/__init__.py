"""Design optimisation: the problem (variables, operating points, objectives, constraints), the
surrogate-side search (NSGA-II on the surrogate, Pareto tools, Sobol' sensitivity), and the
closed loop on the solver (trust-region GP models, SQP on the solver's gradients, its record as
an Optuna study, and the loop as an Optuna sampler).
"""
