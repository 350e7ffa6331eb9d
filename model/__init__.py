"""The classifier side: data folders, recipes, training, saving, loading, prediction.

Heavy imports (TensorFlow) happen inside the functions that need them.
"""
