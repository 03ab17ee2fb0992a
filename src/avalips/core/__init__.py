"""The core layer: errors, the time base, audio and features, phones and viseme maps, the
68-point face, Procrustes. Numpy only; imports nothing else of avalips."""
