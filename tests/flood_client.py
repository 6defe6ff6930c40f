"""A misbehaving client for the fairness tests: floods a teleop socket for a while, reading replies.

    python tests/flood_client.py URL SECONDS TEXT

Prints one JSON line: frames sent, replies read, the rate-limit errors among them, and the close
code if the server closed the socket.
"""

import asyncio
import json
import os
import sys

import aiohttp


async def flood(url: str, seconds: float, text: str) -> None:
    sent, replies, limited, closed = 0, 0, 0, []
    async with aiohttp.ClientSession() as http, http.ws_connect(url) as ws:

        async def read():
            nonlocal replies, limited
            async for msg in ws:
                replies += 1
                limited += "rate limit" in msg.data
            closed.append(ws.close_code)

        reader = asyncio.create_task(read())
        try:
            async with asyncio.timeout(seconds):  # a send blocks once the server stops reading
                while True:
                    for _ in range(50):
                        await ws.send_str(text)
                        sent += 1
                    await asyncio.sleep(0)
        except (TimeoutError, ConnectionError):
            pass
        await asyncio.wait([reader], timeout=1.0)
        reader.cancel()
        # Leave without a closing handshake (it would queue behind the flood): as a killed client.
        result = {"sent": sent, "replies": replies, "rate_limited": limited, "closed": closed[0] if closed else None}
        print(json.dumps(result), flush=True)
        os._exit(0)


if __name__ == "__main__":
    asyncio.run(flood(sys.argv[1], float(sys.argv[2]), sys.argv[3]))
