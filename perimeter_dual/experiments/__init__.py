"""Experiments: the composition root (factory), executor, results store, tables, figures, compare."""
