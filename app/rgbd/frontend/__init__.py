"""Front end: image pyramid -> direct photometric alignment -> keyframe policy -> tracker (direct VO)."""
