"""What an operator uses to drive a cell's services over the bus: :mod:`laif.client.operator`."""
