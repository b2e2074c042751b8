"""Dataset adapters (numpy, no torch): every source's labels mapped into MINC's 23 classes.

smdra (polygon masks, depth), trashnet (weak labels, boxes, object masks), minc (the paper's
preprocessing), composites + textures (heap scenes on real backgrounds), fakes (tiny
generated datasets in each format), augment (scale, flip, turn, crop, colour jitter).
"""
