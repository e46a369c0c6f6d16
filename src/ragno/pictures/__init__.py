"""Pictures for people: frames, boxes and heatmaps drawn with OpenCV (``viz``) and figures of
results with matplotlib (``plots``)."""
