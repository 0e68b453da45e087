"""The paper's evaluation (Sections IX-X): experiments L1-L3, A, S1-S3 and the real-data R1, R2."""
