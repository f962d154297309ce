"""Regenerate the shipped example image and the UR3e's self-view mask: ``python -m exdof.assets``."""

from exdof.assets import EXAMPLE_IMAGE, UR3E_SELF_MASK, render_example, render_self_mask
from exdof.images import write_image
from exdof.models.masks import write_mask_file

if __name__ == "__main__":
    print(write_image(EXAMPLE_IMAGE, render_example()))
    print(write_mask_file(render_self_mask(), UR3E_SELF_MASK))
