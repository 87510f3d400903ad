"""The floor every layer stands on: argument checks, buffer-holding modules, PCA, batched minimisers.

Nothing here imports another layer of facetorch.
"""
