# No image branch (the 3D_ models).
name: none
