"""waste-audit: audit image classifiers for waste-sorting robots.

Importing this package is cheap on purpose: TensorFlow and PyBullet are
imported only inside the commands that need them, so ``audit --help`` is
instant.
"""

__version__ = "0.1.0"
