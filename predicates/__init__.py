"""Task-specific knowledge: each task's named predicates psi_j, safety predicates, lookahead, and
the registry that maps the paper's task names to env constructors and protocol metadata."""
