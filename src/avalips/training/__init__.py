"""The training layer (DESIGN steps 2, 3, 6, 8, 10): corpora, alignment, landmarks, the
prepared store, targets, losses, augmentation, train, derive, evaluate and the voices report.
Imports every layer below it, never cli."""
