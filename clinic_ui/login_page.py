"""The login page: a plain HTML form (a real password input) that shows no patient data."""

from __future__ import annotations

import html

#: The page loads nothing from anywhere; it may only post its form back to this origin.
CSP = ("default-src 'none'; style-src 'unsafe-inline'; form-action 'self'; "
       "frame-ancestors 'none'; base-uri 'none'")
HEADERS = {"Content-Security-Policy": CSP, "Cache-Control": "no-store",
           "X-Content-Type-Options": "nosniff", "Referrer-Policy": "same-origin",
           "X-Frame-Options": "DENY"}

_PAGE = """<!doctype html>
<html lang="en">
<head>
<meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>exotune · log in</title>
<style>
  body {{ margin: 0; min-height: 100vh; display: flex; align-items: center;
         justify-content: center; background: #f4f6f8; color: #1f2933;
         font: 16px/1.5 system-ui, -apple-system, "Segoe UI", sans-serif; }}
  main {{ width: 22rem; background: #fff; padding: 2rem 2.25rem; border-radius: 12px;
         box-shadow: 0 2px 12px rgba(15, 30, 45, .08); }}
  h1 {{ margin: 0; font-size: 1.5rem; font-weight: 600; }}
  p.sub {{ margin: .25rem 0 1.5rem; color: #52606d; }}
  label {{ display: block; margin: 1rem 0 .3rem; font-size: .9rem; color: #3e4c59; }}
  input {{ box-sizing: border-box; width: 100%; padding: .6rem .7rem; font-size: 1rem;
          border: 1px solid #cbd2d9; border-radius: 8px; }}
  input:focus {{ outline: 2px solid #2680c2; border-color: #2680c2; }}
  button {{ margin-top: 1.5rem; width: 100%; padding: .7rem; font-size: 1rem;
           color: #fff; background: #2680c2; border: 0; border-radius: 8px; cursor: pointer; }}
  button:hover {{ background: #186faf; }}
  .msg {{ margin: 0 0 .5rem; padding: .6rem .8rem; border-radius: 8px; font-size: .92rem; }}
  .error {{ background: #fdecea; color: #8a1c1c; }}
  .info {{ background: #e8f1fa; color: #1d4e7a; }}
</style>
</head>
<body>
<main>
  <h1>exotune</h1>
  <p class="sub">Clinician dashboard</p>
  {message}
  <form method="post" action="login" autocomplete="on">
    <label for="email">Email</label>
    <input id="email" name="email" type="email" autocomplete="username" required
           value="{email}" autofocus>
    <label for="password">Password</label>
    <input id="password" name="password" type="password" autocomplete="current-password"
           required>
    <button type="submit">Log in</button>
  </form>
</main>
</body>
</html>
"""


def render(*, error: str = "", info: str = "", email: str = "") -> str:
    message = ""
    if error:
        message = f'<p class="msg error" role="alert">{html.escape(error)}</p>'
    elif info:
        message = f'<p class="msg info" role="status">{html.escape(info)}</p>'
    return _PAGE.format(message=message, email=html.escape(email, quote=True))
