"""Constants that several stages share."""

# ImageNet per-channel RGB mean and standard deviation (of 0-1 pixel values): the normalisation
# of most depth networks' inputs and of PSMNet-style stereo training.
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

# The most pixels (W x H) an input image may have (the largest images.max_pixels, 16384 x 16384):
# OpenCV's own limit (OPENCV_IO_MAX_IMAGE_PIXELS, default 2^30) is set to it (mfsgen/__init__.py).
MAX_PIXELS_LIMIT = 1 << 28

# The most threads a process's ONNX Runtime and OpenCV may be given (executor.threads, curate
# --threads): ONNX Runtime starts them all with the session, so a count far above any machine's
# cores hung or ran out of memory, and one above 2^31 - 1 was a TypeError.
MAX_THREADS = 1024
