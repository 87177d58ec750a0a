"""The Reverb-style replay service: rate limiter and chunk codec so far."""
