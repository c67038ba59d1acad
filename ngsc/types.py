"""The array type every module of `ngsc` and `study` annotates with."""

import numpy as np
from numpy.typing import NDArray

#: a float64 array of any shape (shapes are stated in each docstring)
FloatArray = NDArray[np.float64]
