"""Regenerate the shipped example image: ``python -m exdof.assets``."""

from exdof.assets import EXAMPLE_IMAGE, render_example
from exdof.images import write_image

if __name__ == "__main__":
    print(write_image(EXAMPLE_IMAGE, render_example()))
