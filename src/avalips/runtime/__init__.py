"""The runtime layer (DESIGN step 9): the Animation type, offline and streaming inference,
post-processing, exports, rendering, the server and its client. Imports core, avatar and
network only."""
