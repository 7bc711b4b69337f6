"""The simulator's physics: ground-truth body motion, sensor models, device timing, line faults.

Pure code: given times, it returns arrays and bytes. The real-time emitters (a pyserial ``sim://`` URL
handler and ``isptrack sim`` on pseudo-terminals) live in ``service``.
"""
