# No LiDAR features: the point cloud only places the image features (the Cam_ models).
name: none
