"""Self-supervised monocular depth building blocks: ResNet encoders, depth and pose networks,
view-synthesis geometry, photometric losses, the disparity discriminator."""
