"""Linear algebra of the maps: Dirichlet and Laplacian solves by CHOLMOD or SciPy (:mod:`.solvers`),
algebraic multigrid for the large volume solves (:mod:`.amg`), and thread control of BLAS and OpenMP
(:mod:`.threads`).
"""
