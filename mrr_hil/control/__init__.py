"""Control: the hardware interface, the joints' modes and laws, the paced control loop."""
