"""The process of one rover: its vision in, its observation out, its commands forwarded, safe stop."""
