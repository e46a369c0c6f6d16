"""The process around the network: CPU threads beside DataLoader workers (``threads``), glibc's
allocator (``malloc``), opt-in speed options (``speed``) and the console tables print on
(``console``)."""
