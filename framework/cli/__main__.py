"""``python -m posekit.cli``: the same as the ``posekit`` command."""
from . import main

main()
