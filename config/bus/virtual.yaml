# python-can's in-process virtual bus: unit tests with both ends in one process.
interface: virtual
channel: vccs
