"""The FR3 node beside the robot (its 1 kHz loop served over Zenoh), its client and the real
arm's backend."""
