"""The parameterization algorithms of the paper (CEM, SEM) and their result objects."""
