"""Test textures in standard texture space, shared by the renderer and texture-space tests."""
import cv2
import numpy as np
import skimage.data


def smooth_pattern(size=256):
    """A smooth colour test texture (a few periods of sinusoids per channel)."""
    y, x = np.mgrid[0:size, 0:size] / size
    return np.stack([128 + 100 * np.sin(2 * np.pi * 2 * x), 128 + 100 * np.cos(2 * np.pi * 1.5 * y),
                     128 + 80 * np.sin(2 * np.pi * (x + y))], -1).round().astype(np.uint8)


def astronaut_face(size=256):
    """A real face texture: the face of skimage's astronaut, cropped and resized to the texture square."""
    return cv2.resize(skimage.data.astronaut()[30:230, 150:320], (size, size), interpolation=cv2.INTER_AREA)
