"use strict";
(() => {
  const params = new URLSearchParams(location.search);
  const reason = document.getElementById("reason");
  if (params.get("reason")) { reason.textContent = params.get("reason"); reason.hidden = false; }
  // Only a path on this site: never an open redirect to elsewhere.
  const wanted = params.get("next") || "/dashboard/";
  const next = wanted.startsWith("/") && !wanted.startsWith("//") && !wanted.startsWith("/dashboard/sign-in")
    ? wanted : "/dashboard/";

  document.getElementById("sign-in-form").addEventListener("submit", async (event) => {
    event.preventDefault();
    const given = document.getElementById("token").value.trim();
    const button = document.getElementById("sign-in-button");
    button.disabled = true;
    try {
      const response = await fetch("/api/dashboard/whoami", { headers: { Authorization: "Bearer " + given } });
      if (response.status === 401) throw new Error("This token is neither the admin nor the viewer token, nor a valid named token.");
      if (!response.ok) throw new Error(`The server answered ${response.status}.`);
      const { role, name } = await response.json();
      HW.signIn(given, role, name);
      location.replace(next);
    } catch (error) {
      reason.textContent = error.message;
      reason.hidden = false;
      button.disabled = false;
    }
  });
})();
