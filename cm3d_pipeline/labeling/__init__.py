"""The CM3D labeling stages as plain functions: 2D detections and masks, lifting, refinement."""
