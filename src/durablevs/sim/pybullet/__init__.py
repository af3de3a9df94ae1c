"""PyBullet robot cells (``cell``), their clients and camera conventions (``client``), robots (``robots``) and
dataset collection (``collection``). PyBullet itself is imported only when a client is made."""
