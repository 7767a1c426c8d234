"""Running the network on images: where and how it runs, the image and point conventions, the
Predictor and its results, a whole frame's answer, and the speed benchmark."""
